"""Helpers shared by the benchmark scripts: machine description, repeated timing, and the section writer
for docs/benchmarks.md (each script owns one section between HTML-comment markers and rewrites it)."""

from __future__ import annotations

import datetime
import importlib.metadata
import os
import platform
import re
import statistics
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BENCH_DOC = REPO / "docs" / "benchmarks.md"
DOC_HEADER = """# Benchmarks

Each section below is written by one script in `benchmarks/` (rerun it to refresh that section only):

    uv run python benchmarks/bench_loader.py      # windows/s vs LeRobotDataset (v3, mp4)
    uv run python benchmarks/bench_ingest.py      # ingest frames/s vs LeRobot's dataset writer
    uv run python benchmarks/bench_container.py   # flat file vs Arrow IPC vs Zarr v3 (docs/container_choice.md)
    uv run python benchmarks/bench_ray.py         # Ray executor vs the local pool, scheduling overhead per task

Every script measures this project and its peer side by side in one run on the same synthetic episodes
(`benchmarks/episodes.py`: smooth moving scenes, two 128 px views); machines are shared and noisy, so
numbers are medians over interleaved trials and the ratios are the claim. `--episodes`, `--frames` and
`--trials` scale a run; `--no-doc` prints without rewriting this file. LeRobot decodes with torchcodec
only when FFmpeg's shared libraries are installed (Debian: `apt-get install ffmpeg`), otherwise with
PyAV; the loader script probes every backend that loads and says which one ran.
"""


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def ram_gib() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return float("nan")


def version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def load_average() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def machine_lines(extra_versions: dict[str, str] | None = None) -> list[str]:
    """Markdown bullet lines naming the machine, date and library versions."""
    versions = {
        "python": platform.python_version(),
        "torch": version("torch"),
        "lerobot": version("lerobot"),
        "numpy": version("numpy"),
        "opencv": version("opencv-python-headless"),
    }
    versions.update(extra_versions or {})
    return [
        f"- date: {datetime.datetime.now().astimezone().strftime('%Y-%m-%d %H:%M %Z')}",
        (
            f"- machine: {cpu_model()}, {os.cpu_count()} logical cores, {ram_gib():.0f} GiB RAM, "
            f"load average at start {load_average()} (shared machine)"
        ),
        "- versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()),
    ]


def median(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def time_call(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def interleaved_trials(
    cases: dict[str, Callable[[], float]], trials: int, log: Callable[[str], None] = print
) -> dict[str, list[float]]:
    """Run every case once per trial, rotating the order each trial so drifting machine load spreads over all
    cases. Each callable returns one measurement (a rate); returns case -> list of measurements."""
    names = list(cases)
    results: dict[str, list[float]] = {n: [] for n in names}
    for trial in range(trials):
        order = names[trial % len(names) :] + names[: trial % len(names)]
        for name in order:
            value = cases[name]()
            results[name].append(value)
            log(f"  trial {trial + 1}/{trials} {name}: {value:,.1f}")
    return results


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def write_section(key: str, title: str, body: str, doc: Path = BENCH_DOC) -> None:
    """Replace (or append) the section `key` of `doc`, keeping every other section as it is."""
    begin, end = f"<!-- bench:{key} -->", f"<!-- /bench:{key} -->"
    block = f"{begin}\n## {title}\n\n{body.strip()}\n{end}"
    doc.parent.mkdir(parents=True, exist_ok=True)
    text = doc.read_text() if doc.exists() else DOC_HEADER
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.DOTALL)
    text = (
        pattern.sub(lambda _: block, text) if pattern.search(text) else text.rstrip() + "\n\n" + block + "\n"
    )
    doc.write_text(text)


def fmt(x: float, digits: int = 0) -> str:
    return f"{x:,.{digits}f}"


def write_dated_section(prefix: str, title: str, body: str, stamp: str) -> str:
    """A new section `<prefix>_<stamp>` titled "<title> (<stamp>)": every run keeps its own section, so no
    earlier result is replaced by a later one. Returns the section key."""
    key = f"{prefix}_" + stamp.replace(" ", "_").replace(":", "")
    write_section(key, f"{title} ({stamp})", body)
    print(f"\nadded section {key} to docs/benchmarks.md")
    return key
