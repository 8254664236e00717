"""Cross-check of the evaluation harness: one exported policy, one LIBERO task, the same official init states,
evaluated by `python sim_eval/run.py` (ours) and by LeRobot's own `lerobot-eval --env.type=libero`
(through sim_eval.lerobot_eval, which only adds the offline LIBERO setup). The two success rates must agree
within sampling noise; the per-init-state outcomes are listed side by side.

    python benchmarks/bench_lerobot_eval.py --policy DIR --task 0 --trials 20 --workers 2

DIR comes from `python -m train.export CKPT --out DIR --format lerobot --lerobot-inputs libero` (LeRobot's LIBERO
env feeds an 8-D state without joints: the policy's state names must be among eef pos, axis-angle, gripper).
Both harnesses render at --resolution with LIBERO's standard renderer (lerobot-eval has no other), run
--max-steps policy steps after 10 settle steps, and stop on success. What differs by design: the reset seeding
(ours: np.random seeded from (seed, trial) before each reset; LeRobot: seed 1000 + episode) and the sampling
noise (ours: per query; LeRobot: the policy's export seed at every reset), so single episodes may differ while
the rates should not. Each run adds its own section to docs/benchmarks.md (earlier runs stay).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

from harness import machine_lines, md_table, write_section

from common.typed_cli import POSITIVE_INT, check_ranges, parse

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass
class Options:
    """Success rate of one policy under sim_eval/run.py and under lerobot-eval, same task and init states."""

    policy: str
    """exported policy folder (--format lerobot --lerobot-inputs libero)"""
    suite: str = "libero_spatial"
    task: int = 0
    trials: POSITIVE_INT = 20
    """official init states 0..N-1"""
    max_steps: POSITIVE_INT = 220
    """policy steps per episode (both harnesses)"""
    resolution: POSITIVE_INT = 128
    """render size, px (both harnesses)"""
    workers: POSITIVE_INT = 2
    """env workers (ours) = async env batch (LeRobot)"""
    out: str = "outputs/bench_lerobot_eval"
    skip_ours: bool = False
    skip_lerobot: bool = False

    def __post_init__(self) -> None:
        check_ranges(self)


def run(cmd: list[str], log: Path) -> float:
    """Run `cmd` (output to `log`); its wall time, s. Exits naming the log on failure."""
    start = time.perf_counter()
    with log.open("w") as f:
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT, env=os.environ).returncode
    if rc != 0:
        sys.exit(f"bench_lerobot_eval: {cmd[:3]} exited {rc}; see {log}")
    return time.perf_counter() - start


def ours(args: Options, out: Path) -> tuple[list[bool], float]:
    wall = run(
        [
            sys.executable,
            "sim_eval/run.py",
            "--policy",
            f"checkpoint:{args.policy}",
            "--suite",
            args.suite,
            "--tasks",
            str(args.task),
            "--trials",
            str(args.trials),
            "--workers",
            str(args.workers),
            "--max-steps",
            str(args.max_steps),
            "--resolution",
            str(args.resolution),
            "--render-quality",
            "standard",
            "--allow-render-mismatch",
            "--out",
            str(out),
        ],
        out.with_suffix(".log"),
    )
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines() if line.strip()]
    by_state = {r["init_state"]: bool(r["success"]) for r in rows}
    return [by_state[i] for i in range(args.trials)], wall


def lerobot(args: Options, out: Path) -> tuple[list[bool], float]:
    wall = run(
        [
            sys.executable,
            "-m",
            "sim_eval.lerobot_eval",
            f"--policy.path={args.policy}",
            "--policy.device=cpu",
            "--env.type=libero",
            f"--env.task={args.suite}",
            f"--env.task_ids=[{args.task}]",
            f"--eval.n_episodes={args.trials}",
            f"--eval.batch_size={args.workers}",
            f"--eval.use_async_envs={'true' if args.workers > 1 else 'false'}",
            f"--env.observation_height={args.resolution}",
            f"--env.observation_width={args.resolution}",
            f"--env.episode_length={args.max_steps}",
            f"--output_dir={out}",
        ],
        out.with_suffix(".log"),
    )
    info = json.loads((out / "eval_info.json").read_text())
    (task,) = [t for t in info["per_task"] if t["task_id"] == args.task]
    return [bool(s) for s in task["metrics"]["successes"]][: args.trials], wall  # episode k: init state k


def fisher_two_sided(a: int, n1: int, b: int, n2: int) -> float:
    """Fisher's exact test of a/n1 vs b/n2 (two-sided, summing tables no more likely than the observed)."""
    total, k = n1 + n2, a + b

    def p(x: int) -> float:
        return math.comb(n1, x) * math.comb(n2, k - x) / math.comb(total, k)

    observed = p(a)
    return min(1.0, sum(p(x) for x in range(max(0, k - n2), min(k, n1) + 1) if p(x) <= observed * (1 + 1e-9)))


def main() -> None:
    args = parse(Options, sys.argv[1:], prog="python benchmarks/bench_lerobot_eval.py")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    results = {}
    if not args.skip_ours:
        results["sim_eval/run.py"] = ours(args, out / "ours")
    if not args.skip_lerobot:
        results["lerobot-eval"] = lerobot(args, out / "lerobot")
    rows = [
        [name, f"{sum(s)}/{len(s)}", f"{100 * sum(s) / len(s):.0f} %", f"{wall:.0f}"]
        for name, (s, wall) in results.items()
    ]
    body = [
        f"Policy `{args.policy}`; {args.suite} task {args.task}, official init states 0-{args.trials - 1}, "
        f"{args.max_steps} policy steps, {args.resolution} px, LIBERO's standard renderer, {args.workers} env "
        f"workers / async envs. Command: `python benchmarks/bench_lerobot_eval.py {' '.join(sys.argv[1:])}`.",
        "",
        *machine_lines(),
        "",
        md_table(["harness", "success", "rate", "wall (s)"], rows),
    ]
    if len(results) == 2:
        (a, _), (b, _) = results.values()
        p = fisher_two_sided(sum(a), len(a), sum(b), len(b))
        same = sum(x == y for x, y in zip(a, b, strict=True))
        body += [
            "",
            f"Fisher's exact test (two-sided) of the two rates: p = {p:.2f} "
            f"({'agree' if p >= 0.05 else 'DISAGREE'} at the 5 % level). Same outcome on {same} of {len(a)} init "
            "states (episodes are not paired by design: other reset seeds and sampling noise).",
            "",
            md_table(
                ["init state", *results],
                [[str(i), *("✓" if s[i] else "✗" for s, _ in results.values())] for i in range(args.trials)],
            ),
        ]
    write_section(
        f"lerobot_eval_crosscheck_{stamp.replace(' ', '_')}",
        f"LeRobot's LIBERO harness vs sim_eval ({stamp})",
        "\n".join(body),
    )
    print("\n".join(body))


if __name__ == "__main__":
    main()
