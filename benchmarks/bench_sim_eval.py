"""LIBERO harness acceptance figures: scripted-expert success on libero_spatial, env-steps/s with 1 vs 2 env
workers (rendering on), and the per-step time split into physics / rendering / observation / policy.

    uv run python benchmarks/bench_sim_eval.py [--trials 10 --workers 2 --throughput-episodes 4 --no-write]
    uv run python benchmarks/bench_sim_eval.py --only-success --success-out runs/scripted   # the success table only

1. Success: `python sim_eval/run.py --policy scripted --suite libero_spatial --trials N --workers W
   --no-render` in a subprocess (physics only), per-task successes from its results.jsonl. `--success-out DIR`
   reuses (and completes) an earlier run's folder: run.py skips episodes already in DIR/results.jsonl.
2. Throughput: a `sim_eval.workers.WorkerPool` with 1 and then 2 workers, cameras at `--resolution` px, the
   scripted expert on task 0 with at most `--throughput-steps` policy steps per episode. One warm-up episode
   per worker builds its env first; the timed part is `--throughput-episodes` episodes; env steps = policy
   steps + settle steps.
3. Split: one env in this process, the same init state and expert, timing `env.step` in an env without cameras
   (physics + privileged observables) and in one with the protocol's two cameras (the difference is rendering),
   the conversion to the policy observation (180° rotation, state), and the policy call.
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

os.environ.setdefault("OMP_NUM_THREADS", "1")

from harness import (
    REPO,
    Headline,
    fmt,
    load_average,
    machine_lines,
    md_table,
    median,
    version,
    write_dated_section,
)

from common.typed_cli import parse

sys.path.insert(0, str(REPO))
SUITE = "libero_spatial"


@dataclasses.dataclass
class SimEvalBenchOptions:
    __doc__ = __doc__.splitlines()[0]
    trials: int = 10
    """init states per task for the success run"""
    workers: int = 2
    """env workers of the success run"""
    success_out: str | None = None
    """results folder of the success run (default: a temp dir)"""
    resolution: int = 128
    """camera side for throughput and split"""
    throughput_episodes: int = 4
    """timed episodes per worker count"""
    throughput_steps: int = 40
    """policy steps per throughput episode"""
    split_steps: int = 40
    """timed policy steps per env in the split"""
    split_trials: int = 2
    """interleaved repeats of the split"""
    only_success: bool = False
    """the success run only (no throughput or split timings: they need a quiet machine)"""
    no_write: bool = False
    """print only, leave docs/ alone"""

    @property
    def write(self) -> bool:
        return not self.no_write


def parse_args() -> SimEvalBenchOptions:
    return parse(SimEvalBenchOptions, sys.argv[1:], prog="benchmarks/bench_sim_eval.py")


def success_run(args: SimEvalBenchOptions, out: Path) -> dict:
    cmd = [
        sys.executable,
        "sim_eval/run.py",
        "--policy",
        "scripted",
        "--suite",
        SUITE,
        "--trials",
        str(args.trials),
        "--workers",
        str(args.workers),
        "--no-render",
        "--out",
        str(out),
    ]
    load = load_average()
    start = time.perf_counter()
    subprocess.run(cmd, cwd=REPO, check=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    wall = time.perf_counter() - start
    results = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines() if x.strip()]
    runs = [json.loads(x) for x in (out / "run_log.jsonl").read_text().splitlines() if x.strip()]
    return {
        "cmd": " ".join(["python"] + cmd[1:-1] + ["OUT"]),
        "results": results,
        "wall": wall,
        "load": load,
        "invocations": len(runs),
        "policy_steps": sum(r["policy_steps"] for r in runs),
        "episode_wall": sum(r["wall_seconds"] for r in runs),
    }


def success_rows(results: list[dict]) -> tuple[list[list[str]], int, int]:
    by_task: dict[int, list[dict]] = {}
    for r in results:
        by_task.setdefault(int(r["task_id"]), []).append(r)
    rows, total, wins = [], 0, 0
    for task_id in sorted(by_task):
        rs = sorted(by_task[task_id], key=lambda r: r["trial"])
        ok = [r for r in rs if r["success"]]
        failed = [str(r["init_state"]) for r in rs if not r["success"]]
        steps = median([float(r["steps"]) for r in ok])
        name = (rs[0].get("task") or "").replace("_", " ")
        rows.append(
            [
                str(task_id),
                name,
                f"{len(ok)}/{len(rs)}",
                fmt(steps, 0) if ok else "–",
                ", ".join(failed) or "–",
            ]
        )
        total, wins = total + len(rs), wins + len(ok)
    return rows, wins, total


def goal_text(results: list[dict]) -> str:
    """'met' or the tasks below their goal (issue 35: task 4 >= 80 %, every other task >= 90 %)."""
    below = []
    for task_id in sorted({int(r["task_id"]) for r in results}):
        rs = [r for r in results if int(r["task_id"]) == task_id]
        wins = sum(bool(r["success"]) for r in rs)
        if wins < (0.8 if task_id == 4 else 0.9) * len(rs):
            below.append(f"task {task_id} {wins}/{len(rs)}")
    return "met" if not below else "NOT met (" + ", ".join(below) + ")"


def throughput_case(n_workers: int, args: SimEvalBenchOptions) -> dict:
    from sim_eval.perturbations import Condition
    from sim_eval.policies import ScriptedPickPlace
    from sim_eval.workers import EpisodeJob, WorkerPool, WorkerSettings

    settings = WorkerSettings(args.resolution, True, 7, 10, args.throughput_steps, 5)
    pool = WorkerPool(n_workers, settings, lambda slot: ScriptedPickPlace())
    try:
        warm = [EpisodeJob(SUITE, 0, 40 + i, Condition()) for i in range(n_workers)]
        pool.run(warm, lambda r, t: None)  # every worker builds its env (same task as the timed jobs)
        load = load_average()
        results: list[dict] = []
        jobs = [EpisodeJob(SUITE, 0, i, Condition()) for i in range(args.throughput_episodes)]
        policy_before = pool.policy_seconds
        start = time.perf_counter()
        pool.run(jobs, lambda r, t: results.append(r))
        wall = time.perf_counter() - start
    finally:
        pool.close()
    errors = [r["error"] for r in results if r["error"]]
    if errors:
        raise RuntimeError(f"throughput run with {n_workers} workers: episodes failed: {errors}")
    env_steps = sum(r["steps"] + settings.settle_steps for r in results)
    env_s = sum(r["env_seconds"] for r in results)
    return {
        "workers": n_workers,
        "env_steps": env_steps,
        "wall": wall,
        "steps_s": env_steps / wall,
        "env_ms": 1e3 * env_s / env_steps,
        "policy_ms": 1e3 * (pool.policy_seconds - policy_before) / env_steps,
        "load": load,
        "load_after": load_average(),
    }


def split_case(render: bool, args: SimEvalBenchOptions, trial: int) -> dict:
    """Time one episode segment: env.step, obs conversion and policy per step."""
    import numpy as np

    from sim_eval.episode import LiberoEpisode
    from sim_eval.libero_env import EnvConfig
    from sim_eval.perturbations import Condition
    from sim_eval.policies import ScriptedPickPlace

    cfg = EnvConfig(SUITE, 0, args.resolution, render, max_steps=args.split_steps)
    episode = LiberoEpisode(cfg)
    try:
        policy = ScriptedPickPlace()
        obs = episode.reset(trial, Condition())
        env_s = obs_s = policy_s = 0.0
        for _ in range(args.split_steps):
            t0 = time.perf_counter()
            chunk = policy.predict_action_chunk(obs)  # [1, 7]
            t1 = time.perf_counter()
            raw, _, done, _ = episode.env.step(np.asarray(chunk[0], dtype=np.float64))
            t2 = time.perf_counter()
            obs = episode._policy_obs(raw)
            t3 = time.perf_counter()
            policy_s, env_s, obs_s = policy_s + t1 - t0, env_s + t2 - t1, obs_s + t3 - t2
            episode.steps += 1
            if done:
                break
        n = episode.steps
    finally:
        episode.close()
    return {"env_ms": 1e3 * env_s / n, "obs_ms": 1e3 * obs_s / n, "policy_ms": 1e3 * policy_s / n}


def main() -> None:
    args = parse_args()
    from sim_eval.libero_env import setup_libero

    gl = setup_libero(render=True)["mujoco_gl"]
    head = machine_lines({name: version(name) for name in ("mujoco", "robosuite", "libero")})

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.success_out) if args.success_out else Path(tmp) / "scripted"
        print(f"success run -> {out}", flush=True)
        sr = success_run(args, out)
    rows, wins, total = success_rows(sr["results"])
    rate = wins / total

    body = (
        "\n".join(head)
        + f"\n- MuJoCo GL backend: `{gl}` (Mesa llvmpipe: rendering runs on the CPU cores)\n\n"
    )
    body += (
        f"### Scripted expert on {SUITE} (privileged poses, rim grasp; physics only)\n\n"
        f"Command: `{sr['cmd']}` (seed 7, 10 settle steps, 220 policy steps max; load average at start "
        f"{sr['load']}; {sr['policy_steps']} policy steps in {sr['episode_wall']:.0f} s over "
        f"{sr['invocations']} invocation(s) = {sr['policy_steps'] / max(sr['episode_wall'], 1e-9):.1f} "
        "policy steps/s).\n\n"
    )
    body += md_table(["task", "name", "successes", "median steps (successes)", "failed init states"], rows)
    body += (
        f"\n\n**Result: {wins}/{total} = {100 * rate:.0f} %**; per task (goal: at least 90 % of each task's "
        f"trials, 80 % for task 4, the bowl in the drawer): {goal_text(sr['results'])}.\n\n"
    )
    if not args.only_success:
        body += timing_sections(args)
    print(body)
    if args.write:
        stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        title = "LIBERO harness (sim_eval): scripted expert" + (
            "" if args.only_success else ", workers, step time"
        )
        claim = f"scripted expert on {SUITE}, {args.trials} official init states per task"
        write_dated_section(
            "sim_eval",
            title,
            body,
            stamp,
            headlines=[Headline(claim, f"{wins}/{total} = {100 * rate:.0f} %")],
        )


def timing_sections(args: SimEvalBenchOptions) -> str:
    """Env-steps/s with 1 vs 2 workers and the per-step time split, as markdown."""
    print(f"throughput: 1 vs 2 workers, cameras {args.resolution} px", flush=True)
    tp = {n: throughput_case(n, args) for n in (1, 2)}
    for n, r in tp.items():
        print(f"  {n} worker(s): {r['steps_s']:.2f} env-steps/s ({r['env_steps']} steps, {r['wall']:.1f} s)")
    speedup = tp[2]["steps_s"] / tp[1]["steps_s"]

    print("split: physics-only vs camera env, interleaved", flush=True)
    split: dict[bool, list[dict]] = {False: [], True: []}
    for trial in range(args.split_trials):
        for render in (False, True) if trial % 2 == 0 else (True, False):
            split[render].append(split_case(render, args, trial))
    med = {r: {k: median([c[k] for c in split[r]]) for k in ("env_ms", "obs_ms", "policy_ms")} for r in split}
    physics, render_ms = med[False]["env_ms"], med[True]["env_ms"] - med[False]["env_ms"]
    obs_ms, policy_ms = med[True]["obs_ms"], med[True]["policy_ms"]
    print(
        f"  physics {physics:.1f} ms, rendering {render_ms:.1f} ms, obs {obs_ms:.2f} ms, policy {policy_ms:.2f} ms"
    )
    body = (
        f"### Env-steps/s with 1 vs 2 env workers (two cameras at {args.resolution} px)\n\n"
        f"`WorkerPool` with the scripted expert on task 0, {args.throughput_episodes} timed episodes of at most "
        f"{args.throughput_steps} policy steps + 10 settle steps (replan 5), after one warm-up episode per "
        "worker; env ms = time inside `env.step` per step as the workers measure it (rises when two "
        "workers share two cores), policy ms = main-process inference per env step.\n\n"
    )
    tp_rows = [
        [
            str(n),
            str(r["env_steps"]),
            fmt(r["wall"], 1),
            fmt(r["steps_s"], 2),
            fmt(r["env_ms"], 0),
            fmt(r["policy_ms"], 2),
            r["load"],
            r["load_after"],
        ]
        for n, r in tp.items()
    ]
    body += md_table(
        [
            "workers",
            "env steps",
            "wall s",
            "env-steps/s",
            "env ms/step",
            "policy ms/step",
            "load avg before",
            "load avg after",
        ],
        tp_rows,
    )
    body += (
        f"\n\n**Result: 2 workers / 1 worker = {speedup:.2f}x** (goal >= 1.8x: "
        f"{'met' if speedup >= 1.8 else 'NOT met'}) on {os.cpu_count()} cores. One rendering worker "
        "already uses more than one core (llvmpipe threads, docs/design.md, LIBERO: ~1.2 cores), so two workers on "
        "two cores cannot double; the ceiling there is ~1.5-1.7x, less when other jobs load the machine.\n\n"
    )
    body += (
        f"### Per-step time split (one env in-process, task 0, {args.split_steps} steps, median of "
        f"{args.split_trials} interleaved)\n\n"
    )
    total_ms = physics + render_ms + obs_ms + policy_ms
    split_rows = [
        [
            "physics (`env.step` without cameras: MuJoCo + OSC + observables)",
            fmt(physics, 1),
            f"{100 * physics / total_ms:.0f} %",
        ],
        [
            f"rendering (`env.step` with 2 cameras at {args.resolution} px minus the above)",
            fmt(render_ms, 1),
            f"{100 * render_ms / total_ms:.0f} %",
        ],
        [
            "policy observation (180° rotation, state, privileged copy)",
            fmt(obs_ms, 2),
            f"{100 * obs_ms / total_ms:.1f} %",
        ],
        [
            "policy (scripted expert, one call per step)",
            fmt(policy_ms, 2),
            f"{100 * policy_ms / total_ms:.1f} %",
        ],
    ]
    body += md_table(["part", "ms/step", "share"], split_rows)
    body += (
        "\n\nThe scripted expert is nearly free; a learned policy's forward adds its own time, once per "
        "replan (5 steps) and batched across workers (`predict_action_chunks`)."
    )
    return body


if __name__ == "__main__":
    main()
