"""`python sim_eval/collect.py`: demonstrations from the scripted expert, on new initial states, as LIBERO files.

    python sim_eval/collect.py --suite libero_spatial --tasks 0 --episodes 40 --resolution 128 \
        --render-quality fast --workers 2 --out data/collected/spatial0
    pipeline ingest libero data/collected/spatial0 --out data/spatial0

Initial states: attempt k of task t resets the env after `np.random.seed(collect_seed(seed, t, k))` and keeps
the placement that LIBERO's own samplers drew; the 50 official evaluation init states are never loaded for
a rollout (every attempt records its distance to the nearest one, `official_init_min_distance`: the largest
movable-object displacement in metres, minimised over the 50). LIBERO's reset leaves the arm exactly at its
init qpos while the official init states carry robosuite's default joint noise (std ~0.02 rad), so
`--robot-init-noise` (0.02) adds the same. After the protocol's settle steps the expert runs up to the
suite's step limit; only successful episodes are kept. The cameras are rendered once, during the rollout, at the training
resolution: no second replay.

Output, per kept episode, an HDF5 file `OUT/<suite>/<task name>/seed<seed>_demo.hdf5` in the layout of
LIBERO's processed demos (what `pipeline ingest libero` reads): `data/demo_0/actions` [T, 7] (as the env
received them), `obs/agentview_rgb`, `obs/eye_in_hand_rgb` [T, R, R, 3] uint8 as rendered (OpenGL rows
bottom-up, like LIBERO's files), `obs/ee_pos`, `ee_ori` (axis-angle), `ee_states`, `gripper_states`,
`joint_states`, `states`, `robot_states`, `rewards`, `dones`, and `expert_actions` [T, 7] (the expert's own
commands: equal to `actions` unless `--action-noise` perturbed what the env received), and per camera
`cameras/<camera>/cam_fovy` [T] (degrees), `cam_xpos` [T, 3], `cam_xmat` [T, 9]: MuJoCo's `model.cam_fovy`,
`data.cam_xpos`, `data.cam_xmat` of the camera each frame was rendered from (the wrist camera moves every
step; `pipeline ingest libero` stores them as the views' cameras, docs/format.md "Cameras"); `data` attrs `problem_info`, `env_args`,
`bddl_file_name`, `macros_image_convention` and two of this project's: `obs_alignment = "before_action"`
(obs[k] is the observation actions[k] was chosen from; LIBERO's own files record it after the action) and
`render` (JSON: resolution, quality, cameras). The demo group also keeps `model_file` and `states`, so the
file is a raw robosuite demo as well.

Resumable: `OUT/attempts.jsonl` gets one line per finished attempt (after its file is in place); a rerun
with the same settings skips them. Attempts run in rounds: round 1 makes `--episodes` attempts per task,
each later round as many as are still missing, until every task has `--episodes` kept episodes or
`--max-attempts`. The kept set is a function of the seeds only (not of the worker count). Reports:
`OUT/report.json` and `OUT/report.md` (attempts vs kept per task).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

if __package__ in (None, ""):  # run as a script from anywhere: make the repo root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.exitcodes import BadInput, run_entry
from common.typed_cli import NON_NEGATIVE_INT, POSITIVE_INT, check_ranges, parse, ranged
from pipeline.fsutil import LOCK_FILE, OutputLock, check_run_settings
from sim_eval.libero_env import RENDER_QUALITIES, SEED, SETTLE_STEPS, SUITES, setup_libero

SETTINGS_FILE = "collect_settings.json"
ATTEMPTS_FILE = "attempts.jsonl"
# settings that change which episodes are kept or what their files hold
CONTENT_KEYS = (
    "suite",
    "policy",
    "expert",
    "seed",
    "resolution",
    "render_quality",
    "robot_init_noise",
    "settle_steps",
    "max_steps",
    "eval_seed",
    "action_noise",
)


class CollectError(RuntimeError):
    """Collection ran and could not produce what was asked (no successful episode for a task)."""


def collect_seed(seed: int, task_id: int, attempt: int) -> int:
    """np.random seed of attempt `attempt` on task `task_id`: a stream of its own per collection seed."""
    return 1_000_000_007 * (1 + seed) + 100_000 * task_id + attempt


@dataclasses.dataclass
class CollectOptions:
    """Demonstrations from the scripted expert, on new initial states, as LIBERO files."""

    suite: Literal[SUITES]  # type: ignore[valid-type]
    """LIBERO suite"""
    out: str
    """output folder (demo files, attempts.jsonl, report.*)"""
    tasks: str = "0"
    """comma-separated task ids, or 'all'"""
    episodes: POSITIVE_INT = 20
    """successful episodes to keep per task"""
    max_attempts: Annotated[
        ranged(int, 1, optional=True), tyro.conf.arg(help_behavior_hint="(default: 3x)")
    ] = None
    """attempts per task at most (default 3 x --episodes)"""
    resolution: ranged(int, 16, 2048) = 128
    """camera size (px, square): the training resolution"""
    render_quality: Literal[RENDER_QUALITIES] = "fast"  # type: ignore[valid-type]
    """fast: no MSAA, 1024 px shadow maps, no reflections (2-3x faster on llvmpipe; libero_env.FAST_RENDER);
    evaluation renders the same"""
    workers: POSITIVE_INT = 1
    """env worker processes"""
    seed: int = 0
    """collection seed (initial placements: collect_seed())"""
    robot_init_noise: ranged(float, 0.0) = 0.02
    """gaussian noise (rad) on the arm joints of each new initial state; the official init states have it
    (robosuite's default initialization_noise, 0.02)"""
    expert_gain: Annotated[
        ranged(float, 0.0, above=True, optional=True),
        tyro.conf.arg(help_behavior_hint="(default: ScriptedConfig.gain)"),
    ] = None
    """the scripted expert's P gain (action = clip(gain * (waypoint - eef)))"""
    action_noise: ranged(float, 0.0) = 0.0
    """std of gaussian noise added to the executed xyz action (DART-style: the expert then corrects from
    off-trajectory states); `actions` hold what the env received, `expert_actions` the expert's own commands
    (ingest with --action-key expert_actions)"""
    settle_steps: NON_NEGATIVE_INT = SETTLE_STEPS
    """no-op steps after each reset before the expert acts (LIBERO protocol)"""
    max_steps: Annotated[
        ranged(int, 1, optional=True), tyro.conf.arg(help_behavior_hint="(default: suite protocol)")
    ] = None
    """expert steps per attempt"""
    no_progress: bool = False
    """no progress bar"""

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.max_attempts is None:
            self.max_attempts = 3 * self.episodes
        if self.max_attempts < self.episodes:
            raise ValueError(f"--max-attempts {self.max_attempts} < --episodes {self.episodes}")

    @property
    def progress(self) -> bool:
        return not self.no_progress


def parse_args(argv: list[str] | None = None) -> CollectOptions:
    return parse(CollectOptions, sys.argv[1:] if argv is None else argv, prog="sim_eval/collect.py")


def check_settings(out: Path, settings: dict[str, Any]) -> None:
    check_run_settings(out / SETTINGS_FILE, settings, CONTENT_KEYS, "earlier attempts")


def read_attempts(path: Path) -> dict[tuple[int, int], dict[str, Any]]:
    """(task_id, attempt) -> record; a truncated last line (a killed run) is ignored."""
    from sim_eval.report import read_jsonl

    try:
        records = read_jsonl(path)
    except ValueError as e:
        raise BadInput(str(e)) from None
    return {(int(rec["task_id"]), int(rec["attempt"])): rec for _, rec in records}


def kept_count(records: dict[tuple[int, int], dict[str, Any]], task_id: int, out: Path) -> int:
    return sum(
        1 for (t, _), r in records.items() if t == task_id and r.get("file") and (out / r["file"]).is_file()
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    try:
        return collect(args)
    except CollectError as e:  # ran and kept nothing for a task: FAILED (exit 1)
        raise SystemExit(f"collect: {e}") from None


def collect(args: CollectOptions) -> dict[str, Any]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    setup_libero(render=True)
    from tqdm import tqdm

    from sim_eval.demo_file import write_demo
    from sim_eval.libero_env import MAX_STEPS, list_tasks
    from sim_eval.perturbations import Condition
    from sim_eval.policies import PolicySpec, ScriptedConfig, ScriptedPickPlace
    from sim_eval.run import parse_tasks
    from sim_eval.workers import EpisodeJob, WorkerPool, WorkerSettings

    tasks_info = list_tasks(args.suite)
    task_ids = parse_tasks(args.tasks, len(tasks_info), args.suite)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with OutputLock(out / LOCK_FILE, f"collection output {out}", "choose another --out"):
        expert = ScriptedConfig() if args.expert_gain is None else ScriptedConfig(gain=args.expert_gain)
        settings = {
            "suite": args.suite,
            "tasks": task_ids,
            "episodes": args.episodes,
            "max_attempts": args.max_attempts,
            "policy": "scripted",
            "expert": asdict(expert),
            "seed": args.seed,
            "resolution": args.resolution,
            "render_quality": args.render_quality,
            "robot_init_noise": args.robot_init_noise,
            "settle_steps": args.settle_steps,
            "action_noise": args.action_noise,
            "max_steps": args.max_steps or MAX_STEPS[args.suite],
            "eval_seed": SEED,
            "workers": args.workers,
        }
        check_settings(out, settings)
        print("collect settings: " + json.dumps(settings, sort_keys=True), flush=True)
        records = read_attempts(out / ATTEMPTS_FILE)
        policy = PolicySpec("scripted", lambda slot: ScriptedPickPlace(expert))
        worker_settings = WorkerSettings(
            args.resolution,
            True,
            SEED,
            args.settle_steps,
            args.max_steps,
            1,
            render_quality=args.render_quality,
            robot_init_noise=args.robot_init_noise,
        )
        start = time.perf_counter()
        none = Condition(())
        pool = None
        bar = tqdm(
            total=args.episodes * len(task_ids),
            desc=f"collect {args.suite}",
            unit="demo",
            disable=not args.progress,
            dynamic_ncols=True,
            initial=sum(min(args.episodes, kept_count(records, t, out)) for t in task_ids),
        )
        try:
            with open(out / ATTEMPTS_FILE, "a") as log:
                while True:
                    jobs = []
                    for t in task_ids:
                        missing = args.episodes - kept_count(records, t, out)
                        untried = [k for k in range(args.max_attempts) if (t, k) not in records]
                        for k in untried[: max(0, missing)]:
                            jobs.append(
                                EpisodeJob(
                                    args.suite,
                                    t,
                                    k,
                                    none,
                                    sampled_seed=collect_seed(args.seed, t, k),
                                    collect=True,
                                    action_noise=args.action_noise,
                                )
                            )
                    if not jobs:
                        break
                    if pool is None:
                        pool = WorkerPool(args.workers, worker_settings, policy.factory)

                    def on_result(result: dict[str, Any], trace) -> None:
                        t, k = int(result["task_id"]), int(result["trial"])
                        rec = {
                            "task_id": t,
                            "attempt": k,
                            "seed": collect_seed(args.seed, t, k),
                            "success": bool(result["success"]),
                            "steps": int(result["steps"]),
                            "error": result.get("error"),
                            "episode_seconds": result.get("episode_seconds"),
                            "official_init_min_distance": result.get("official_init_min_distance"),
                            "file": None,
                        }
                        if result["success"] and trace is not None and trace.policy_actions:
                            info = tasks_info[t]
                            rel = Path(args.suite) / info.name / f"seed{rec['seed']}_demo.hdf5"
                            write_demo(out / rel, info, trace, rec, settings)
                            rec["file"] = str(rel)
                            bar.update(1)
                        log.write(json.dumps(rec, sort_keys=True) + "\n")
                        log.flush()
                        records[(t, k)] = rec
                        n = len(records)
                        bar.set_postfix(attempts=n, kept=sum(1 for r in records.values() if r["file"]))

                    pool.run(jobs, on_result)
        finally:
            if pool is not None:
                pool.close()
            bar.close()
        report = write_report(out, records, task_ids, tasks_info, args, time.perf_counter() - start)
        empty = [t for t in task_ids if report["tasks"][str(t)]["kept"] == 0]
        if empty:
            raise CollectError(
                f"no successful episode for task(s) {empty} of {args.suite} after "
                f"{args.max_attempts} attempts each (report: {out / 'report.md'})"
            )
        short = [t for t in task_ids if report["tasks"][str(t)]["kept"] < args.episodes]
        if short:
            print(
                f"warning: tasks {short} kept fewer than {args.episodes} episodes (--max-attempts "
                f"{args.max_attempts}); see {out / 'report.md'}",
                file=sys.stderr,
                flush=True,
            )
        print(f"done: {report['kept']} episodes kept of {report['attempts']} attempts -> {out}", flush=True)
        return report


def write_report(
    out: Path, records: dict, task_ids: list[int], tasks_info, args, wall: float
) -> dict[str, Any]:
    tasks = {}
    for t in task_ids:
        recs = [r for (task, _), r in sorted(records.items()) if task == t]
        kept = [r for r in recs if r["file"] and (out / r["file"]).is_file()]
        distances = [
            r["official_init_min_distance"] for r in recs if r.get("official_init_min_distance") is not None
        ]
        tasks[str(t)] = {
            "task": tasks_info[t].name,
            "instruction": tasks_info[t].language,
            "attempts": len(recs),
            "kept": len(kept),
            "failed": sum(1 for r in recs if not r["success"]),
            "errors": sum(1 for r in recs if r.get("error")),
            "kept_steps_mean": round(sum(r["steps"] for r in kept) / len(kept), 1) if kept else None,
            "official_init_min_distance": min(distances) if distances else None,
        }
    report = {
        "suite": args.suite,
        "attempts": sum(v["attempts"] for v in tasks.values()),
        "kept": sum(v["kept"] for v in tasks.values()),
        "wall_seconds_last_run": round(wall, 1),
        "tasks": tasks,
    }
    (out / "report.json").write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")
    lines = [
        f"# Collected demonstrations: {args.suite}",
        "",
        f"Scripted expert, new initial states (collect seed {args.seed}), {args.resolution} px, render "
        f"{args.render_quality}; last run {wall:.0f} s with {args.workers} worker(s).",
        "",
        "| task | instruction | attempts | kept | failed | mean steps (kept) | nearest official init state |",
        "|---|---|---|---|---|---|---|",
    ]
    for t, v in tasks.items():
        dist = "-" if v["official_init_min_distance"] is None else f"{v['official_init_min_distance']:.4f}"
        lines.append(
            f"| {t} | {v['instruction']} | {v['attempts']} | {v['kept']} | {v['failed']} | "
            f"{v['kept_steps_mean']} | {dist} |"
        )
    lines += ["", f"Total: {report['kept']} kept of {report['attempts']} attempts.", ""]
    (out / "report.md").write_text("\n".join(lines))
    return report


if __name__ == "__main__":
    sys.exit(run_entry(main))
