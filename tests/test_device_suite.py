"""benchmarks/device_suite.py keeps working without a GPU: `--dry-run` runs every case at tiny sizes on the CPU
(each measured row gives a positive rate, each other row says why it was skipped) and writes nothing; without a
device every GPU row says it was not measured and why."""

from __future__ import annotations

import re

import device_suite  # noqa: E402
import pytest
import torch
from harness import BENCH_DOC  # noqa: E402

RATE = re.compile(r"([\d,]+(?:\.\d+)?) (windows/s|timesteps/s|cached frames/s|samples/s)|median ([\d,.]+) ms")


def value(result: str) -> float:
    match = RATE.search(result)
    assert match, result
    return float((match.group(1) or match.group(3)).replace(",", ""))


def test_dry_run_runs_every_case_at_tiny_sizes(tmp_path):
    before = BENCH_DOC.read_bytes()
    rows = device_suite.run_suite(device_suite.SuiteOptions(dry_run=True, work=str(tmp_path)))
    assert list(dict.fromkeys(r["case"] for r in rows)) == list(device_suite.CASES)  # every case, in order
    measured = [r for r in rows if not r["result"].startswith(("skipped", "not measured"))]
    skipped = [r for r in rows if r not in measured]
    assert {r["case"] for r in measured} == {"loader", "vggt", "latency", "train_eager"}
    for r in measured:
        assert value(r["result"]) > 0, r
    for r in skipped:
        assert ":" in r["result"] and len(r["result"].split(":", 1)[1].strip()) > 10, r  # says why
    assert any("cache-vggt" in r["setting"] and "cached frames/s" in r["result"] for r in measured)
    assert any("nvJPEG" in r["setting"] and "no CUDA" in r["result"] for r in skipped)
    assert all(r["case"] in {"train_compiled", "latency_compiled", "vggt", "loader"} for r in skipped)
    assert BENCH_DOC.read_bytes() == before  # a dry run writes nothing


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the suite on a machine without a GPU")
def test_without_a_device_every_case_says_it_was_not_measured(tmp_path):
    rows = device_suite.run_suite(device_suite.SuiteOptions(work=str(tmp_path)))
    assert {r["case"] for r in rows} == set(device_suite.CASES)
    assert all(r["result"] == device_suite.NOT_LENT for r in rows), rows
    assert "| loader |" in device_suite.table(rows)
