"""Reports from results.jsonl: summary.json, summary.md (per-task / per-suite and LIBERO-Plus tables),
a bar chart PNG (matplotlib) and MP4 videos (PyAV).

Rates: a task's rate is successes / episodes of that task, with its Wilson 95 % score interval; a suite's
rate is the mean of its task rates (equal to the episode mean when every task has the same number of
trials). A LIBERO-Plus column is the success rate over every episode whose condition perturbs only that
dimension (all severities pooled); `Avg` is the mean of the columns that have episodes.

Failure analysis (sim_eval/failures.py): every failed episode's class, counted per task and per suite and
condition, split into "language" (moved the other object of the goal object's kind: the other bowl) and
"manipulation" (grasped nothing, dropped, placed off the target, timed out holding it); `other_moved` and
`other_on_target` count the episodes (successes too) that moved the other bowl / left it on the target.
Episodes recorded before the analysis existed (no `outcome`) count as `unclassified`.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from sim_eval.failures import FAILURE_CLASSES, LANGUAGE_CLASSES, MANIPULATION_CLASSES
from sim_eval.perturbations import TABLE_COLUMNS

RESULTS_FILE = "results.jsonl"


def episode_key(r: dict[str, Any]) -> tuple[str, int, int, str]:
    return (r["suite"], int(r["task_id"]), int(r["trial"]), r["condition"])


def read_jsonl(path: Path) -> list[tuple[int, dict[str, Any]]]:
    """(line number, record) of an append-only JSONL log; [] when absent. A truncated last line (a run killed
    mid-write) is dropped; an invalid line anywhere else raises ValueError naming the file and line."""
    out: list[tuple[int, dict[str, Any]]] = []
    if not path.exists():
        return out
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                out.append((lineno, json.loads(line)))
            except json.JSONDecodeError:
                if f.read().strip():
                    raise ValueError(f"{path}:{lineno}: not valid JSON: {line[:80]!r}") from None
                break
    return out


def read_results(path: Path) -> list[dict[str, Any]]:
    """Episode records of a results.jsonl; a later line for the same episode replaces an earlier one."""
    by_key: dict[tuple, dict[str, Any]] = {}
    for lineno, rec in read_jsonl(path):
        for k in ("suite", "task_id", "trial", "condition", "success"):
            if k not in rec:
                raise ValueError(f"{path}:{lineno}: episode record lacks key {k!r}")
        by_key[episode_key(rec)] = rec
    return list(by_key.values())


def _rate(successes: int, episodes: int) -> float | None:
    return successes / episodes if episodes else None


def wilson_interval(successes: int, episodes: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial rate (95 % for the default z); (0, 1) without episodes."""
    if episodes == 0:
        return 0.0, 1.0
    p = successes / episodes
    centre = (p + z * z / (2 * episodes)) / (1 + z * z / episodes)
    half = z / (1 + z * z / episodes) * float(np.sqrt(p * (1 - p) / episodes + z * z / (4 * episodes**2)))
    return max(0.0, centre - half), min(1.0, centre + half)


def _failure(r: dict[str, Any]) -> str | None:
    """The failure class of an episode record (None for a success)."""
    if r["success"]:
        return None
    return str((r.get("outcome") or {}).get("failure") or "unclassified")


def failure_counts(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Failure classes of `records` (every class, zeros included), their language / manipulation split, and
    the episodes that moved the other object of the goal object's kind / left it on the target."""
    classes = dict.fromkeys(FAILURE_CLASSES, 0)
    for r in records:
        failure = _failure(r)
        if failure is not None:
            classes[failure] = classes.get(failure, 0) + 1
    outcomes = [r.get("outcome") or {} for r in records]
    return {
        "classes": classes,
        "failed": sum(classes.values()),
        "language": sum(classes[c] for c in LANGUAGE_CLASSES),
        "manipulation": sum(classes[c] for c in MANIPULATION_CLASSES),
        "other_moved": sum(1 for o in outcomes if o.get("other_moved")),
        "other_on_target": sum(1 for o in outcomes if o.get("other_on_target")),
    }


def summarize(results: list[dict[str, Any]], settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """Per-condition / per-suite / per-task rates and the LIBERO-Plus row."""
    tasks: dict[tuple[str, str, int], list[dict[str, Any]]] = defaultdict(list)
    names: dict[tuple[str, int], str] = {}
    told: dict[tuple[str, int], int] = {}  # task -> the task whose instruction it was told
    dims: dict[str, list[bool]] = defaultdict(list)
    errors: dict[str, int] = defaultdict(int)
    for r in results:
        tasks[(r["condition"], r["suite"], int(r["task_id"]))].append(r)
        if r.get("instruction_task") is not None:
            told[(r["suite"], int(r["task_id"]))] = int(r["instruction_task"])
        if r.get("task"):
            names[(r["suite"], int(r["task_id"]))] = r["task"]
        if r.get("dimension"):
            dims[r["dimension"]].append(bool(r["success"]))
        if r.get("error"):
            errors[str(r["error"])] += 1
    conditions: dict[str, Any] = {}
    for (cond, suite, task_id), records in sorted(tasks.items()):
        entry = conditions.setdefault(cond, {"suites": {}})
        suite_entry = entry["suites"].setdefault(suite, {"tasks": {}, "records": []})
        successes = sum(bool(r["success"]) for r in records)
        suite_entry["records"] += records
        suite_entry["tasks"][str(task_id)] = {
            "task": names.get((suite, task_id)),
            "instruction_task": told.get((suite, task_id), task_id),
            "episodes": len(records),
            "successes": successes,
            "success_rate": _rate(successes, len(records)),
            "wilson95": list(wilson_interval(successes, len(records))),
            "failures": failure_counts(records),
        }
    for entry in conditions.values():
        for suite_entry in entry["suites"].values():
            rates = [t["success_rate"] for t in suite_entry["tasks"].values()]
            suite_entry["success_rate"] = float(np.mean(rates))
            suite_entry["episodes"] = sum(t["episodes"] for t in suite_entry["tasks"].values())
            suite_entry["successes"] = sum(t["successes"] for t in suite_entry["tasks"].values())
            suite_entry["failures"] = failure_counts(suite_entry.pop("records"))
    plus = {col: _rate(int(sum(dims[col])), len(dims[col])) for col in TABLE_COLUMNS}
    present = [v for v in plus.values() if v is not None]
    plus["Avg"] = float(np.mean(present)) if present else None
    return {
        "settings": settings or {},
        "episodes": len(results),
        "successes": int(sum(bool(r["success"]) for r in results)),
        "conditions": conditions,
        "libero_plus": plus,
        "libero_plus_episodes": {col: len(dims[col]) for col in TABLE_COLUMNS},
        "errors": dict(errors),
        "timing": _timing(results),
    }


def _timing(results: list[dict[str, Any]]) -> dict[str, float | None]:
    steps = sum(int(r.get("steps", 0)) for r in results)
    env_s = sum(float(r.get("env_seconds", 0.0)) for r in results)
    return {"policy_steps": steps, "env_seconds_per_step": env_s / steps if steps else None}


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


FAILURE_LABELS = {  # failure class -> column of the report (language first, then manipulation)
    "moved_other": "moved the other object of its kind (language)",
    "grasped_nothing": "grasped nothing",
    "dropped": "dropped it",
    "placed_off_target": "placed it off the target",
    "timed_out": "timed out holding it",
    "error": "error",
    "unclassified": "unclassified",
}


def failure_lines(suite_entry: dict[str, Any]) -> list[str]:
    """Markdown table of the failure classes per task of one suite and condition."""
    tasks = suite_entry["tasks"]
    classes = [c for c in FAILURE_LABELS if c != "unclassified" or suite_entry["failures"]["classes"][c]]
    head = [
        "task",
        "told task",
        "failed",
        *(FAILURE_LABELS[c] for c in classes),
        "other moved",
        "other on target",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---:|" * len(head)]
    rows = [(tid, t["instruction_task"], t["failures"]) for tid, t in tasks.items()]
    rows.append(("**all**", "", suite_entry["failures"]))
    for tid, told, f in rows:
        cells = [str(tid), str(told), str(f["failed"]), *(str(f["classes"][c]) for c in classes)]
        lines.append("| " + " | ".join([*cells, str(f["other_moved"]), str(f["other_on_target"])]) + " |")
    f = suite_entry["failures"]
    lines += [
        "",
        f"Of {f['failed']} failed episodes: **{f['language']} language** (moved the other object of the goal "
        f"object's kind) and **{f['manipulation']} manipulation** (the right object: grasped nothing, "
        f"dropped, placed off the target, timed out); {f['classes']['error']} errors. In "
        f"{f['other_moved']} of {suite_entry['episodes']} episodes the other object moved, in "
        f"{f['other_on_target']} it ended on the target.",
    ]
    return lines


def markdown(summary: dict[str, Any]) -> str:
    lines = ["# sim_eval summary", ""]
    settings = summary.get("settings") or {}
    if settings:
        lines += ["| setting | value |", "|---|---|"]
        lines += [
            f"| {k} | `{json.dumps(v) if not isinstance(v, str) else v}` |"
            for k, v in sorted(settings.items())
        ]
        lines.append("")
    for cond, entry in summary["conditions"].items():
        for suite, suite_entry in entry["suites"].items():
            lines += [
                f"## {suite} · condition `{cond}`",
                "",
                "| task | name | episodes | successes | success % | Wilson 95 % |",
                "|---:|---|---:|---:|---:|---:|",
            ]
            for task_id, t in suite_entry["tasks"].items():
                low, high = t["wilson95"]
                lines.append(
                    f"| {task_id} | {t['task'] or ''} | {t['episodes']} | {t['successes']} | "
                    f"{_pct(t['success_rate'])} | {_pct(low)}-{_pct(high)} |"
                )
            lines.append(
                f"| **all** | **{suite}** | {suite_entry['episodes']} | {suite_entry['successes']} | "
                f"**{_pct(suite_entry['success_rate'])}** | |"
            )
            lines += ["", f"### Failure analysis · {suite} · `{cond}`", "", *failure_lines(suite_entry), ""]
    plus = summary["libero_plus"]
    cols = list(TABLE_COLUMNS) + ["Avg"]
    lines += [
        "## LIBERO-Plus-style robustness (success %)",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---:|" * len(cols),
        "| " + " | ".join(_pct(plus[c]) for c in cols) + " |",
        "",
    ]
    if summary.get("errors"):
        lines += ["## Episode errors", "", "| reason | episodes |", "|---|---:|"]
        lines += [f"| {k} | {v} |" for k, v in sorted(summary["errors"].items())]
        lines.append("")
    return "\n".join(lines)


def bar_chart(summary: dict[str, Any], path: Path) -> Path | None:
    """Per-task success bars for every condition (+ the LIBERO-Plus row); None if matplotlib is absent."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    groups = [
        (f"{suite}/{tid}", cond, t["success_rate"])
        for cond, e in summary["conditions"].items()
        for suite, s in e["suites"].items()
        for tid, t in s["tasks"].items()
    ]
    labels = sorted({g for g, _, _ in groups}, key=lambda x: (x.split("/")[0], int(x.split("/")[1])))
    conds = list(summary["conditions"])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), gridspec_kw={"width_ratios": [3, 1]})
    width = 0.8 / max(1, len(conds))
    for i, cond in enumerate(conds):
        vals = {g: r for g, c, r in groups if c == cond}
        axes[0].bar(
            np.arange(len(labels)) + i * width,
            [100 * (vals.get(g) or 0.0) for g in labels],
            width,
            label=cond,
        )
    axes[0].set_xticks(np.arange(len(labels)) + 0.4 - width / 2, labels, rotation=45, ha="right")
    axes[0].set_ylabel("success %")
    axes[0].set_ylim(0, 100)
    axes[0].legend(fontsize=7)
    plus = summary["libero_plus"]
    cols = list(TABLE_COLUMNS) + ["Avg"]
    axes[1].bar(cols, [100 * (plus[c] or 0.0) for c in cols])
    axes[1].set_ylim(0, 100)
    axes[1].tick_params(axis="x", rotation=45)
    axes[1].set_title("LIBERO-Plus-style")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_video(frames: list[np.ndarray], path: Path, fps: int = 20) -> Path:
    """H.264 MP4 of uint8 [H, W, 3] frames (PyAV)."""
    import av

    if not frames:
        raise ValueError(f"video {path}: no frames")
    height, width, _ = frames[0].shape
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height = width - width % 2, height - height % 2
        stream.pix_fmt = "yuv420p"
        for frame in frames:
            img = np.ascontiguousarray(frame[: stream.height, : stream.width])
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def write_reports(out_dir: Path, settings: dict[str, Any] | None = None) -> dict[str, Any]:
    """summary.json, summary.md and summary.png from out_dir/results.jsonl; returns the summary."""
    summary = summarize(read_results(out_dir / RESULTS_FILE), settings)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    (out_dir / "summary.md").write_text(markdown(summary))
    bar_chart(summary, out_dir / "summary.png")
    return summary
