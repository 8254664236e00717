"""`python sim_eval/run.py`: evaluate a policy on LIBERO in robosuite (standard protocol + perturbations).

    python sim_eval/run.py --policy scripted --suite libero_spatial --tasks 0,3 --trials 10 --workers 2 \
        --perturb none camera=2 all=1 --out runs/eval_scripted

Writes OUT/settings.json (every protocol setting; a rerun with other settings is refused), OUT/results.jsonl
(one JSON line per episode, appended as episodes finish; a rerun skips finished episodes; each failed episode
classified from the simulator state: sim_eval/failures.py), OUT/summary.json, OUT/summary.md (per-task success
with Wilson intervals, failure classes: language vs manipulation), OUT/summary.png, OUT/run_log.jsonl (wall
time, steps/s per invocation), OUT/videos/*.mp4 (first --video episodes) and, with --record DIR, raw demos
under DIR. `--instruction-shift 1` tells every task another task's instruction (does the policy read it?).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

if __package__ in (None, ""):  # run as a script from anywhere: make the repo root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.contract import LIBERO_INIT_STATES
from common.exitcodes import BadInput, run_entry
from common.typed_cli import NON_NEGATIVE_INT, POSITIVE_INT, check_ranges, parse, ranged
from pipeline.fsutil import LOCK_FILE, OutputLock, check_run_settings
from sim_eval.libero_env import (
    MAX_STEPS,
    RENDER_QUALITIES,
    RENDER_RESOLUTION,
    SEED,
    SETTLE_STEPS,
    SUITES,
    setup_libero,
)
from sim_eval.perturbations import expand_conditions

# settings that change episode outcomes: a rerun into the same --out must match them
PROTOCOL_KEYS = (
    "policy",
    "checkpoint_sha256",
    "suite",
    "seed",
    "settle_steps",
    "max_steps",
    "replan_steps",
    "resolution",
    "render",
    "render_quality",
    "reset_seeding",
    "policy_noise",
    "paraphrases",
    "instruction_from",
    "observation",
)
RESET_SEEDING = "per_trial"  # np.random.seed(libero_env.reset_seed(seed, trial)) before every reset
# a stochastic checkpoint policy is reseeded before every query from (seed, episode, query): workers.sampling_seed
POLICY_NOISE = "per_query_seed"


@dataclasses.dataclass
class EvalOptions:
    """Evaluate a policy on LIBERO in robosuite (standard protocol + perturbations). The defaults evaluate
    every task of the suite on 50 trials each: 500 episodes for a 10-task suite, hours on a CPU (measured on a
    2-core machine: ~3.5 min per 10 episodes of libero_spatial at 128 px, fast render, 2 workers); narrow it
    with --tasks and --trials."""

    policy: str
    """checkpoint:PATH | scripted | noop | random | python:MODULE:ATTR"""
    suite: Literal[SUITES]  # type: ignore[valid-type]
    """LIBERO suite"""
    out: str
    """output folder (results.jsonl, summary.*)"""
    tasks: str = "all"
    """comma-separated task ids, or 'all'"""
    trials: str = str(LIBERO_INIT_STATES)
    """trials per task: N (trials 0..N-1), A-B (trials A..B) or a comma list; init state = trial % 50"""
    workers: POSITIVE_INT = 1
    """env worker processes"""
    replan_steps: POSITIVE_INT = 5
    """actions of each chunk executed before re-querying"""
    perturb: Annotated[
        tuple[str, ...],
        tyro.conf.arg(
            metavar="NAME=SEVERITY ...", help_behavior_hint="(default: none = the standard protocol)"
        ),
    ] = ()
    """conditions, each NAME=S or NAME=S+NAME=S (joint); 'none' = standard; 'all=S' = every dimension"""
    paraphrases: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: none)")] = None
    """JSON {instruction: [paraphrase, ...]} for language"""
    instruction_shift: NON_NEGATIVE_INT = 0
    """tell each task of --tasks the instruction of the task this many places after it in --tasks (cyclic;
    0 = its own): scene, goal and success stay the task's own, and the report counts how often the policy
    moved the other object of the goal object's kind (the other bowl) instead"""
    record: Annotated[str | None, tyro.conf.arg(metavar="DIR", help_behavior_hint="(default: off)")] = None
    """save rollouts as raw robosuite demos under DIR"""
    record_failures: bool = False
    """with --record, keep failed episodes too"""
    video: Annotated[NON_NEGATIVE_INT, tyro.conf.arg(aliases=("--videos",))] = 0
    """MP4s of the first N episodes"""
    resolution: Annotated[
        ranged(int, 16, 2048, optional=True),
        tyro.conf.arg(
            help=f"render size (px, square); default: the policy's training render if it records one, else "
            f"{RENDER_RESOLUTION} (protocol)",
            help_behavior_hint="",
        ),
    ] = None
    render_quality: Annotated[
        Literal[RENDER_QUALITIES] | None,  # type: ignore[valid-type]
        tyro.conf.arg(help_behavior_hint=""),
    ] = None
    """standard (LIBERO's) or fast (no MSAA/reflections, small shadow maps); default: the policy's training
    render if it records one, else standard"""
    allow_render_mismatch: bool = False
    """evaluate a policy at another render resolution/quality than its training data (robustness runs)"""
    no_render: bool = False
    """no cameras (privileged-state policies only)"""
    seed: int = SEED
    """evaluation seed (per-trial reset seeds derive from it)"""
    settle_steps: NON_NEGATIVE_INT = SETTLE_STEPS
    """no-op steps after each reset before the policy acts (LIBERO protocol)"""
    max_steps: Annotated[
        ranged(int, 1, optional=True),
        tyro.conf.arg(
            help=f"policy steps per episode (default per suite: {MAX_STEPS})", help_behavior_hint=""
        ),
    ] = None
    trial_ids: list[int] = dataclasses.field(init=False, repr=False)

    def __post_init__(self) -> None:
        check_ranges(self)
        self.perturb = tuple(self.perturb)
        self.trial_ids = parse_trials(self.trials)


def parse_args(argv: list[str] | None = None) -> EvalOptions:
    return parse(EvalOptions, sys.argv[1:] if argv is None else argv, prog="sim_eval/run.py")


def parse_trials(text: str) -> list[int]:
    """ "20" -> 0..19; "30-49" -> 30..49; "0,5,7" -> [0, 5, 7] (sorted, unique)."""
    text = str(text).strip()
    try:
        if "-" in text and "," not in text:
            first, last = (int(x) for x in text.split("-", 1))
            ids = list(range(first, last + 1))
        elif "," in text:
            ids = sorted({int(x) for x in text.split(",") if x.strip()})
        else:
            ids = list(range(int(text)))
    except ValueError:
        raise ValueError(
            f"--trials {text!r}: expected N, A-B or a comma-separated list of integers"
        ) from None
    if not ids or min(ids) < 0:
        raise ValueError(f"--trials {text!r}: needs at least one trial, all >= 0")
    return ids


def resolve_render(args: EvalOptions, observation: dict[str, Any]) -> tuple[int, str]:
    """(resolution, quality) of the cameras: the flags, else the policy's training render, else the protocol.

    A policy whose training data records its render (collected demos) is refused at another resolution or
    quality unless --allow-render-mismatch: its images would not be the ones it learned from.
    """
    trained = observation.get("render") or {}
    resolution = args.resolution or int(trained.get("resolution", RENDER_RESOLUTION))
    quality = args.render_quality or str(trained.get("quality", "standard"))
    if trained and not args.allow_render_mismatch and not args.no_render:
        want = (int(trained.get("resolution", resolution)), str(trained.get("quality", quality)))
        if (resolution, quality) != want:
            raise BadInput(
                f"--policy {args.policy}: trained on renders at {want[0]} px, quality {want[1]!r}; this run "
                f"renders at {resolution} px, quality {quality!r} (pass --allow-render-mismatch to evaluate anyway)"
            )
    return resolution, quality


def parse_tasks(text: str, n_tasks: int, suite: str) -> list[int]:
    if text == "all":
        return list(range(n_tasks))
    try:
        ids = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise BadInput(f"--tasks {text!r}: expected comma-separated integers or 'all'") from None
    bad = [i for i in ids if not 0 <= i < n_tasks]
    if bad or not ids:
        raise BadInput(f"--tasks {text!r}: suite {suite} has tasks 0..{n_tasks - 1}; bad ids {bad or text}")
    return ids


def instruction_sources(task_ids: list[int], shift: int) -> dict[int, int] | None:
    """task -> the task whose instruction it is told (--instruction-shift); None for their own."""
    if shift == 0:
        return None
    if shift % len(task_ids) == 0:
        raise BadInput(
            f"--instruction-shift {shift} over --tasks {','.join(map(str, task_ids))} gives every task its own "
            "instruction; choose a shift that is not a multiple of the number of tasks"
        )
    return {t: task_ids[(i + shift) % len(task_ids)] for i, t in enumerate(task_ids)}


def check_settings(out: Path, settings: dict[str, Any]) -> None:
    """Refuse to append to an OUT whose earlier results came from different protocol settings."""
    check_run_settings(out / "settings.json", settings, PROTOCOL_KEYS, "earlier results")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    libero_settings = setup_libero(render=not args.no_render)
    from tqdm import tqdm

    from sim_eval.libero_env import list_tasks
    from sim_eval.policies import PolicyLoadError, make_policy_factory
    from sim_eval.record import DemoRecorder
    from sim_eval.report import RESULTS_FILE, episode_key, read_results, write_reports, write_video
    from sim_eval.workers import EpisodeJob, WorkerPool, WorkerSettings

    tasks_info = list_tasks(args.suite)
    task_ids = parse_tasks(args.tasks, len(tasks_info), args.suite)
    told = instruction_sources(task_ids, args.instruction_shift)
    try:
        conditions = expand_conditions(args.perturb, args.paraphrases)
    except ValueError as e:
        raise BadInput(str(e)) from None
    try:
        policy = make_policy_factory(args.policy, seed=args.seed)
    except PolicyLoadError as e:
        raise BadInput(str(e)) from None
    observation = policy.observation or {}
    if args.no_render and observation.get("layout") == "dataset":
        raise BadInput(
            f"--policy {args.policy}: its training views {sorted(observation['images'])} need "
            "rendered cameras; drop --no-render"
        )
    resolution, render_quality = resolve_render(args, observation)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with OutputLock(out / LOCK_FILE, f"evaluation output {out}", "choose another --out"):
        settings = {
            "policy": args.policy,
            "checkpoint_sha256": policy.checkpoint_sha256,
            "suite": args.suite,
            "tasks": task_ids,
            "trials": args.trial_ids,
            "workers": args.workers,
            "replan_steps": args.replan_steps,
            "conditions": [c.label for c in conditions],
            "paraphrases": args.paraphrases,
            "instruction_from": None if told is None else {str(t): u for t, u in told.items()},
            "seed": args.seed,
            "settle_steps": args.settle_steps,
            "max_steps": args.max_steps or MAX_STEPS[args.suite],
            "resolution": resolution,
            "render": not args.no_render,
            "render_quality": render_quality,
            "reset_seeding": RESET_SEEDING,
            "policy_noise": POLICY_NOISE,
            "rotate_180": observation.get("orientation") == "rotate180",  # what the policy's images are
            "observation": observation,
            "mujoco_gl": libero_settings["mujoco_gl"],
            "libero_config": libero_settings["config_file"],
            "record": args.record,
            "video": args.video,
        }
        check_settings(out, settings)
        print("sim_eval settings: " + json.dumps(settings, sort_keys=True), flush=True)
        print(
            f"policy observation ({observation.get('layout')}): orientation {observation.get('orientation')}, "
            f"images {observation.get('images')}, state {observation.get('state')}",
            flush=True,
        )

        done = {episode_key(r) for r in read_results(out / RESULTS_FILE)}
        all_jobs = [
            EpisodeJob(args.suite, t, trial, cond, instruction_task=None if told is None else told[t])
            for cond in conditions
            for t in task_ids
            for trial in args.trial_ids
        ]
        video_keys = {j.key for j in all_jobs[: args.video]} if not args.no_render else set()
        jobs = [
            dataclasses.replace(j, keep_frames=j.key in video_keys, record=args.record is not None)
            for j in all_jobs
            if j.key not in done
        ]
        print(
            f"{len(all_jobs)} episodes, {len(all_jobs) - len(jobs)} already in {out / RESULTS_FILE}, {len(jobs)} to run",
            flush=True,
        )
        recorder = (
            DemoRecorder(Path(args.record), success_only=not args.record_failures) if args.record else None
        )
        worker_settings = WorkerSettings(
            resolution,
            not args.no_render,
            args.seed,
            args.settle_steps,
            args.max_steps,
            args.replan_steps,
            render_quality=render_quality,
        )
        start = time.perf_counter()
        counts = {"steps": 0, "successes": 0, "episodes": 0}
        bar = tqdm(total=len(jobs), desc=f"{args.suite} {args.policy}", unit="ep", dynamic_ncols=True)
        with open(out / RESULTS_FILE, "a") as results_file:

            def on_result(result: dict[str, Any], trace) -> None:
                results_file.write(json.dumps(result, sort_keys=True) + "\n")
                results_file.flush()
                counts["steps"] += int(result["steps"])
                counts["successes"] += int(result["success"])
                counts["episodes"] += 1
                if trace is not None and recorder is not None and trace.states:
                    recorder.add(result, trace.states, trace.actions, trace.model_xml)
                if trace is not None and trace.frames:
                    name = f"{result['suite']}_task{result['task_id']}_trial{result['trial']}_{result['condition']}.mp4"
                    write_video(trace.frames, out / "videos" / name.replace("=", "-").replace("+", "_"))
                elapsed = time.perf_counter() - start
                bar.set_postfix(
                    success=f"{counts['successes']}/{counts['episodes']}",
                    steps_s=f"{counts['steps'] / max(elapsed, 1e-9):.1f}",
                )
                bar.update(1)

            pool = WorkerPool(args.workers, worker_settings, policy.factory) if jobs else None
            try:
                if pool is not None:
                    pool.run(jobs, on_result)
            finally:
                if pool is not None:
                    pool.close()
                bar.close()
        wall = time.perf_counter() - start
        run_log = {
            "workers": args.workers,
            "episodes": counts["episodes"],
            "policy_steps": counts["steps"],
            "wall_seconds": round(wall, 3),
            "steps_per_second": round(counts["steps"] / wall, 3) if wall else None,
            "policy_seconds": round(pool.policy_seconds, 3) if pool else 0.0,
            "worker_restarts": pool.restarts if pool else 0,
        }
        with open(out / "run_log.jsonl", "a") as f:
            f.write(json.dumps(run_log, sort_keys=True) + "\n")
        summary = write_reports(out, settings)
        summary["last_run"] = run_log
        (out / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
        print(f"done: {summary['successes']}/{summary['episodes']} successes; {run_log}", flush=True)
        print(f"reports: {out / 'summary.md'}", flush=True)
        return summary


if __name__ == "__main__":
    sys.exit(run_entry(main))
