"""The benchmark document's generator (benchmarks/harness.py): the table of current figures built from the
sections' headline lines, superseded runs moved verbatim to the archive, and docs/benchmarks.md as a refresh
leaves it."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO

from benchmarks import harness

INTRO = "# Benchmarks\n\nIntro written by hand.\n"
OLD_LOADER = """<!-- bench:loader -->
## Loader: windows/s

- date: 2026-12-13 06:15 UTC

**Result: 14.8x**
<!-- /bench:loader -->"""
NEW_LOADER = """<!-- bench:loader_2026-12-18_1008_UTC -->
## Loader: windows/s (2026-12-18 10:08 UTC)

<!-- headline: loader windows/s, 0 workers | 27.7x | LeRobotDataset (torchcodec) -->
<!-- headline: loader windows/s, 2 workers | 19.1x | LeRobotDataset (torchcodec) -->

**Result: 27.7x**
<!-- /bench:loader_2026-12-18_1008_UTC -->"""
PILOT_1 = """<!-- bench:learning_pilot -->
## Learning: pilot runs (hand-run, 2026-12-17)

<!-- headline: pilot success | 6/20 | -->
<!-- /bench:learning_pilot -->"""
PILOT_2 = """<!-- bench:learning_pilot_2 -->
## Learning: pilot runs, continued (hand-run, 2026-12-17, 2026-12-21)

<!-- headline: pilot success | 17/20 | noop: 0/10 -->
<!-- /bench:learning_pilot_2 -->"""
EXPECTED_TABLE = """| claim | figure | peer | date | section |
|---|---|---|---|---|
| loader windows/s, 0 workers | 27.7x | LeRobotDataset (torchcodec) | 2026-12-18 | [loader_2026-12-18_1008_UTC](#loader-windowss-2026-12-18-1008-utc) |
| loader windows/s, 2 workers | 19.1x | LeRobotDataset (torchcodec) | 2026-12-18 | [loader_2026-12-18_1008_UTC](#loader-windowss-2026-12-18-1008-utc) |
| pilot success | 17/20 | noop: 0/10 | 2026-12-21 | [learning_pilot_2](#learning-pilot-runs-continued-hand-run-2026-12-17-2026-12-21) |"""


def test_refresh_builds_the_table_and_archives_older_runs(tmp_path):
    doc, archive = tmp_path / "benchmarks.md", tmp_path / "benchmarks_archive.md"
    doc.write_text("\n\n".join([INTRO, OLD_LOADER, PILOT_1, NEW_LOADER, PILOT_2]) + "\n")
    moved = harness.refresh(doc)
    assert moved == ["loader", "learning_pilot"]
    text, kept = doc.read_text(), archive.read_text()
    assert text.startswith(INTRO)  # the hand-written intro stays, the table follows it
    assert text.index(harness.TABLE_BEGIN) < text.index("<!-- bench:")
    table = text.split(harness.TABLE_BEGIN)[1].split(harness.TABLE_END)[0]
    assert EXPECTED_TABLE in table
    assert NEW_LOADER in text and PILOT_2 in text  # the newest run of each benchmark stays, verbatim
    assert OLD_LOADER not in text and PILOT_1 not in text
    assert OLD_LOADER in kept and PILOT_1 in kept and kept.startswith(harness.ARCHIVE_HEADER)
    # a second refresh changes nothing; a section written later replaces the current one and archives it
    harness.refresh(doc)
    assert doc.read_text() == text and archive.read_text() == kept
    harness.write_section(
        "loader_2026-12-22_0900_UTC",
        "Loader: windows/s (2026-12-22 09:00 UTC)",
        "**Result: 30.0x**",
        doc,
        headlines=[harness.Headline("loader windows/s, 0 workers", "30.0x", "LeRobotDataset (torchcodec)")],
    )
    text, kept = doc.read_text(), archive.read_text()
    assert NEW_LOADER in kept and NEW_LOADER not in text and OLD_LOADER in kept
    table = text.split(harness.TABLE_BEGIN)[1].split(harness.TABLE_END)[0]
    rows = [line for line in table.splitlines() if "loader" in line]
    assert rows == [
        "| loader windows/s, 0 workers | 30.0x | LeRobotDataset (torchcodec) | 2026-12-22 | "
        "[loader_2026-12-22_0900_UTC](#loader-windowss-2026-12-22-0900-utc) |"
    ]


def test_write_section_positional_call_into_a_new_document(tmp_path):
    """The positional call that bench_robustness and bench_lerobot_eval make still writes one section (no
    headline: no table row) into a new document that gets the standard intro."""
    doc = tmp_path / "docs" / "benchmarks.md"
    harness.write_section("robustness_2026-12-21T2215", "Robustness (2026-12-21 22:15)", "body text", doc)
    text = doc.read_text()
    assert text.startswith(harness.DOC_HEADER)
    (section,) = harness.sections(text)
    assert (section.name, section.date, section.headlines) == ("robustness", "2026-12-21 22:15", [])
    assert "(no headlines yet)" in text
    assert not (tmp_path / "docs" / "benchmarks_archive.md").exists()


def test_benchmarks_md_is_as_a_refresh_leaves_it():
    """docs/benchmarks.md's table is current and it holds no superseded run (`harness.py --check`)."""
    result = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "harness.py"), "--check"], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
