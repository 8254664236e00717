"""Helpers shared by the benchmark scripts: machine description, repeated timing, and the section writer
for docs/benchmarks.md (each script owns one section between HTML-comment markers and rewrites it)."""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import os
import platform
import re
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

REPO = Path(__file__).resolve().parents[1]
BENCH_DOC = REPO / "docs" / "benchmarks.md"
DOC_HEADER = """# Benchmarks

The table of current figures below holds the headline figure(s) of the newest run of every benchmark, each
linking to its section. Each section is written by one script in `benchmarks/` and says when, on which machine
(load average, library versions) and how it was measured; the script states the section's headline figures in
its `<!-- headline: claim | figure | peer -->` lines. Every run writes its own dated section, and the section of
the run it supersedes moves, verbatim, to [benchmarks_archive.md](benchmarks_archive.md). The table is rebuilt
whenever a section is written, or by `uv run python benchmarks/harness.py` (`--check`: is it current?).

    uv run python benchmarks/bench_loader.py      # windows/s vs LeRobotDataset (v3, mp4)
    uv run python benchmarks/bench_ingest.py      # ingest frames/s vs LeRobot's dataset writer
    uv run python benchmarks/bench_container.py   # flat file vs Arrow IPC vs Zarr v3 (docs/container_choice.md)
    uv run python benchmarks/bench_vggt.py        # VGGT-Omega forward time/memory, cache storage and fidelity
    uv run python benchmarks/bench_droid_ingest.py  # DROID RLDS -> shards, passthrough vs re-encode, 1 vs 2 workers
    uv run python benchmarks/bench_model.py       # tiny GWM-VLA fwd+bwd, world-model mask variants
    uv run python benchmarks/bench_train.py       # debug-recipe step split, 1 vs 2 processes (torchrun)
    uv run python benchmarks/bench_train.py --peers  # torchrun train/pretrain.py vs lerobot-train (+ accelerate, 2 procs)
    uv run python benchmarks/bench_loader_cpu.py  # loader CPU s per 1,000 windows (main + workers) vs bare JPEG decode
    uv run python benchmarks/device_suite.py      # one GPU, <= 8 min: VGGT-Omega 1B, paper step + MFU, loader, latency
    uv run python benchmarks/bench_sim_eval.py    # scripted expert success, env-steps/s 1 vs 2 workers, step split

Each row's date and section say when and where it was measured (most ran on the project's shared 2-core CPU
machine, AMD EPYC, 24 GiB, no GPU; the device suite's section says whether a GPU was lent to it). Every script
measures this project and its peer side by side in one run on the same data; machines are shared and noisy, so
numbers are medians over interleaved trials and the ratios are the claim. `--no-doc` prints without rewriting
this file. LeRobot decodes with torchcodec when FFmpeg's shared libraries load, otherwise with PyAV; the loader
script probes every backend that loads and says which one ran.
"""
ARCHIVE_HEADER = """# Benchmarks: earlier runs

Sections of docs/benchmarks.md that a newer run of the same benchmark superseded, kept verbatim as they were
written (their own dates, machines and versions); the current figures are at the top of
[benchmarks.md](benchmarks.md).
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


class Headline(NamedTuple):
    """One headline figure of a section: what is claimed, the figure (a ratio or a number with its unit, as the
    section states it) and what it is compared with ("" when nothing is). Written into the section as a
    `<!-- headline: claim | figure | peer -->` line; the table at the top of docs/benchmarks.md is built from
    these lines."""

    claim: str
    figure: str
    peer: str = ""


@dataclasses.dataclass(frozen=True)
class Section:
    """One `<!-- bench:KEY -->` ... `<!-- /bench:KEY -->` block of a benchmark document, verbatim in `text`."""

    key: str
    title: str
    text: str

    @property
    def name(self) -> str:
        """The benchmark the section belongs to: its key without the run's stamp (`loader_2026-12-18_0053_UTC`
        -> `loader`, `robustness_2026-12-21T2215` -> `robustness`) and without a continuation number
        (`learning_pilot_3` -> `learning_pilot`). Sections of one name are runs of one benchmark."""
        return re.sub(r"_\d+$", "", STAMP.sub("", self.key))

    @property
    def date(self) -> str:
        """When it was measured, "YYYY-MM-DD HH:MM" (or "YYYY-MM-DD"): the stamp of its key, else its
        `- date:` line, else the last date its title names (a hand-written section extended by later runs
        names each), else the first date in its text; "" when it names none."""
        if m := STAMP.search(self.key):
            return f"{m['day']} {m['hour']}:{m['minute']}"
        found = DATE_LINE.search(self.text) or ([*DATE.finditer(self.title)] or [None])[-1]
        if m := found or DATE.search(self.text):
            return m["day"] + (f" {m['hour']}:{m['minute']}" if m["hour"] else "")
        return ""

    @property
    def headlines(self) -> list[Headline]:
        return [Headline(*(part.strip() for part in m.groups())) for m in HEADLINE.finditer(self.text)]

    @property
    def anchor(self) -> str:
        """The id a Markdown renderer (GitHub's rule) gives the section's `## title`: lower case, punctuation
        dropped, spaces as hyphens."""
        return re.sub(r"[^\w\- ]", "", self.title.lower()).replace(" ", "-")


SECTION = re.compile(
    r"<!-- bench:(?P<key>\S+) -->\n## (?P<title>[^\n]*)\n.*?<!-- /bench:(?P=key) -->", re.DOTALL
)
STAMP = re.compile(r"_(?P<day>\d{4}-\d{2}-\d{2})[T_](?P<hour>\d{2}):?(?P<minute>\d{2})(?:_UTC)?$")
DATE = re.compile(r"(?P<day>\d{4}-\d{2}-\d{2})(?:[ T](?P<hour>\d{2}):(?P<minute>\d{2}))?")
DATE_LINE = re.compile(r"^- date: " + DATE.pattern, re.MULTILINE)
HEADLINE = re.compile(r"^<!-- headline: ([^|\n]*)\|([^|\n]*)\|([^|\n]*?) -->$", re.MULTILINE)
TABLE_BEGIN = (
    "<!-- bench-table: generated from the headline lines of the sections below; do not edit by hand -->"
)
TABLE_END = "<!-- /bench-table -->"


def sections(text: str) -> list[Section]:
    """Every benchmark section of a document, in document order."""
    return [Section(m["key"], m["title"], m[0]) for m in SECTION.finditer(text)]


def headline_lines(headlines: Sequence[Headline]) -> str:
    for h in headlines:
        for part in h:
            if "|" in part or "\n" in part or "-->" in part:
                raise ValueError(f"headline {h}: a part may hold no '|', newline or '-->'")
    lines = "".join(f"<!-- headline: {h.claim} | {h.figure} | {h.peer} -->\n" for h in headlines)
    return lines + "\n" if lines else ""


def current_table(current: Sequence[Section], archive_name: str) -> str:
    """The generated block at the top of docs/benchmarks.md: one row per headline of the newest section of
    every benchmark."""
    rows = [
        [h.claim, h.figure, h.peer or "-", s.date.split(" ")[0], f"[{s.key}](#{s.anchor})"]
        for s in current
        for h in s.headlines
    ]
    table = md_table(["claim", "figure", "peer", "date", "section"], rows) if rows else "(no headlines yet)"
    return (
        f"{TABLE_BEGIN}\n## Current figures\n\n"
        "The headline figure(s) of the newest run of every benchmark (each from its section's `<!-- headline -->` "
        f"lines; the sections say how they were measured). Earlier runs: [{archive_name}]({archive_name}).\n\n"
        f"{table}\n{TABLE_END}"
    )


def refresh(doc: Path = BENCH_DOC, archive: Path | None = None) -> list[str]:
    """Move every section that a newer section of the same benchmark supersedes from `doc` to `archive`
    (default: benchmarks_archive.md beside it; kept verbatim, replacing an archived copy of the same key) and
    rebuild the table of current figures at the top of `doc`. Returns the keys it moved. Both files are
    replaced atomically (the archive first, so a section is never in neither)."""
    archive = archive or doc.with_name("benchmarks_archive.md")
    text = doc.read_text()
    found = sections(text)
    newest: dict[str, Section] = {}
    for s in found:
        if s.name not in newest or s.date >= newest[s.name].date:
            newest[s.name] = s
    old = [s for s in found if newest[s.name] is not s]
    if old:
        kept = archive.read_text() if archive.exists() else ARCHIVE_HEADER
        for s in old:
            kept = _put(kept, s)
            text = text.replace(s.text + "\n", "", 1).replace(s.text, "", 1)
        _write_atomic(archive, kept)
    table = current_table(sections(text), archive.name)
    if TABLE_BEGIN in text and TABLE_END in text:
        head, rest = text.split(TABLE_BEGIN, 1)
        text = head + table + rest.split(TABLE_END, 1)[1]
    else:  # first refresh: after the intro, before the first section
        first = text.find("<!-- bench:")
        cut = len(text) if first < 0 else first
        text = text[:cut].rstrip() + "\n\n" + table + "\n\n" + text[cut:]
    text = re.sub(r"\n{3,}", "\n\n", text).rstrip() + "\n"
    _write_atomic(doc, text)
    return [s.key for s in old]


def _put(text: str, section: Section) -> str:
    """`text` with `section` replacing the section of the same key, or appended."""
    pattern = re.compile(
        re.escape(f"<!-- bench:{section.key} -->") + r".*?" + re.escape(f"<!-- /bench:{section.key} -->"),
        re.DOTALL,
    )
    if pattern.search(text):
        return pattern.sub(lambda _: section.text, text)
    return text.rstrip() + "\n\n" + section.text + "\n"


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_section(
    key: str, title: str, body: str, doc: Path = BENCH_DOC, headlines: Sequence[Headline] = ()
) -> None:
    """Replace (or append) the section `key` of `doc`, keeping every other section as it is; `headlines`
    become the section's `<!-- headline -->` lines. Then `refresh`: sections it supersedes move to the
    archive and the table of current figures is rebuilt."""
    block = f"<!-- bench:{key} -->\n## {title}\n\n{headline_lines(headlines)}{body.strip()}\n<!-- /bench:{key} -->"
    text = doc.read_text() if doc.exists() else DOC_HEADER
    _write_atomic(doc, _put(text, Section(key, title, block)))
    refresh(doc)
    if not headlines:
        print(
            f"note: section {key} declares no headline figure, so the table of {doc.name} has no row for it"
        )


def fmt(x: float, digits: int = 0) -> str:
    return f"{x:,.{digits}f}"


def write_dated_section(
    prefix: str, title: str, body: str, stamp: str, headlines: Sequence[Headline] = ()
) -> str:
    """A new section `<prefix>_<stamp>` titled "<title> (<stamp>)": every run writes its own section, and the
    section of the previous run moves to docs/benchmarks_archive.md (`refresh`), so no earlier result is lost.
    Returns the section key."""
    key = f"{prefix}_" + stamp.replace(" ", "_").replace(":", "")
    write_section(key, f"{title} ({stamp})", body, headlines=headlines)
    print(f"\nadded section {key} to docs/benchmarks.md")
    return key


@dataclasses.dataclass
class TableOptions:
    """Rebuild the table of current figures at the top of docs/benchmarks.md from its sections' headline lines
    and move superseded runs to docs/benchmarks_archive.md (what every section write does)."""

    doc: str = str(BENCH_DOC)
    """the benchmark document"""
    check: bool = False
    """change nothing; exit 1 when the document is not as a refresh would leave it"""


def main(argv: Sequence[str] | None = None) -> int:
    from common.exitcodes import BAD_INPUT
    from common.typed_cli import parse

    args = parse(TableOptions, sys.argv[1:] if argv is None else argv, prog="python benchmarks/harness.py")
    doc = Path(args.doc)
    if not doc.is_file():
        print(f"error: {doc}: no such file", file=sys.stderr)
        return BAD_INPUT
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            copy, archive = Path(tmp) / doc.name, Path(tmp) / "benchmarks_archive.md"
            shutil.copyfile(doc, copy)
            moved = refresh(copy, archive)
            if moved or copy.read_text() != doc.read_text():
                print(f"{doc} is stale: run python benchmarks/harness.py", file=sys.stderr)
                return 1
        print(f"{doc} is up to date")
        return 0
    moved = refresh(doc)
    print(f"rebuilt the table of {doc}" + (f"; archived {', '.join(moved)}" if moved else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
