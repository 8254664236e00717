"""sim_eval report tables from a known results.jsonl (no simulator needed)."""

from __future__ import annotations

import json

import pytest

from sim_eval.perturbations import expand_conditions, parse_condition
from sim_eval.report import markdown, read_results, summarize, write_reports


def _rec(task, trial, cond, success, dim=None, err=None):
    return {
        "suite": "libero_spatial",
        "task_id": task,
        "task": f"task_{task}",
        "trial": trial,
        "condition": cond,
        "dimension": dim,
        "success": success,
        "steps": 10,
        "env_seconds": 0.5,
        "error": err,
    }


def test_tables_from_known_results(tmp_path):
    recs = [
        # standard: task 0 3/4, task 1 1/2 -> suite = mean(0.75, 0.5) = 0.625 (episode mean would be 4/6)
        *[_rec(0, i, "none", s) for i, s in enumerate([True, True, True, False])],
        *[_rec(1, i, "none", s) for i, s in enumerate([True, False])],
        # camera: severity 1 and 2 pooled -> 1/4 ; noise 2/2 ; light 0/2
        _rec(0, 0, "camera=1", True, "Camera"),
        _rec(0, 1, "camera=1", False, "Camera"),
        _rec(0, 0, "camera=2", False, "Camera"),
        _rec(0, 1, "camera=2", False, "Camera"),
        _rec(0, 0, "fog=1", True, "Noise"),
        _rec(0, 1, "gaussian=3", True, "Noise"),
        _rec(0, 0, "light=1", False, "Light", err="policy output contains NaN or inf"),
        _rec(0, 1, "light=1", False, "Light"),
    ]
    path = tmp_path / "results.jsonl"
    # a duplicate line for the same episode: the later one wins (task 1 trial 1 flips to success)
    lines = [json.dumps(r) for r in recs] + [json.dumps(_rec(1, 1, "none", True))]
    path.write_text("\n".join(lines) + "\n" + '{"suite": "libero_spa')  # truncated last line of a killed run
    results = read_results(path)
    assert len(results) == len(recs)
    summary = summarize(results)
    std = summary["conditions"]["none"]["suites"]["libero_spatial"]
    assert std["tasks"]["0"]["success_rate"] == pytest.approx(0.75)
    assert std["tasks"]["1"]["success_rate"] == pytest.approx(1.0)
    assert std["success_rate"] == pytest.approx((0.75 + 1.0) / 2)
    assert (std["episodes"], std["successes"]) == (6, 5)
    plus = summary["libero_plus"]
    assert plus["Camera"] == pytest.approx(0.25)
    assert plus["Noise"] == pytest.approx(1.0)
    assert plus["Light"] == pytest.approx(0.0)
    assert plus["Robot"] is None and plus["Layout"] is None
    assert plus["Avg"] == pytest.approx((0.25 + 1.0 + 0.0) / 3)
    assert summary["errors"] == {"policy output contains NaN or inf": 1}
    md = markdown(summary)
    assert "| Camera | Robot | Language | Light | Background | Noise | Layout | Avg |" in md
    assert "| 25.0 | – | – | 0.0 | – | 100.0 | – | 41.7 |" in md
    assert "| **all** | **libero_spatial** | 6 | 5 | **87.5** |" in md


def test_write_reports_files_and_chart(tmp_path):
    (tmp_path / "results.jsonl").write_text(json.dumps(_rec(0, 0, "none", True)) + "\n")
    summary = write_reports(tmp_path, {"policy": "noop"})
    loaded = json.loads((tmp_path / "summary.json").read_text())
    assert loaded["successes"] == summary["successes"] == 1
    assert loaded["settings"] == {"policy": "noop"}
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return
    png = (tmp_path / "summary.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_corrupt_results_line_names_file(tmp_path):
    path = tmp_path / "results.jsonl"
    path.write_text("not json\n" + json.dumps(_rec(0, 0, "none", True)) + "\n")
    with pytest.raises(ValueError, match=r"results.jsonl:1"):
        read_results(path)


def test_condition_parsing():
    assert parse_condition("camera=2+fog=1").label == "camera=2+fog=1"
    assert parse_condition("camera=2+fog=1").dimension is None  # two dimensions: not a table column
    assert parse_condition("gaussian=1+blur=2").dimension == "Noise"
    assert [c.label for c in expand_conditions(["all=1"])] == [
        "camera=1",
        "robot=1",
        "language=1",
        "light=1",
        "background=1",
        "noise=1",
        "layout=1",
        "distractor=1",
    ]
    assert parse_condition("distractor=2").dimension == "Layout"
    assert expand_conditions([])[0].label == "none"
    with pytest.raises(ValueError, match="unknown perturbation 'zoom'"):
        parse_condition("zoom=1")
    with pytest.raises(ValueError, match="severity"):
        parse_condition("camera=-1")
    with pytest.raises(ValueError, match="NAME=SEVERITY"):
        parse_condition("camera")


def test_write_video_round_trips_through_pyav(tmp_path):
    import av
    import numpy as np

    from sim_eval.report import write_video

    frames = [np.full((64, 64, 3), 10 * i, np.uint8) for i in range(12)]
    path = write_video(frames, tmp_path / "ep.mp4")
    with av.open(str(path)) as container:
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(decoded) == 12 and decoded[0].shape == (64, 64, 3)
    brightness = [float(f.mean()) for f in decoded]
    assert brightness[-1] > brightness[0] + 80  # the frames' content, in order


def _outcome(failure, other_moved=(), other_on_target=()):
    return {"failure": failure, "other_moved": list(other_moved), "other_on_target": list(other_on_target)}


def test_failure_classes_split_language_from_manipulation():
    bowl = "akita_black_bowl_2"
    recs = [
        {**_rec(0, 0, "none", True), "outcome": _outcome(None, [bowl])},  # success, the other bowl nudged
        {**_rec(0, 1, "none", False), "outcome": _outcome("moved_other", [bowl], [bowl])},
        {**_rec(0, 2, "none", False), "outcome": _outcome("grasped_nothing")},
        {**_rec(1, 0, "none", False), "outcome": _outcome("dropped")},
        {**_rec(1, 1, "none", False), "outcome": _outcome("timed_out")},
        _rec(1, 2, "none", False),  # recorded before the analysis: no outcome
        {**_rec(1, 3, "none", False, err="policy raised"), "outcome": _outcome("error")},
    ]
    std = summarize(recs)["conditions"]["none"]["suites"]["libero_spatial"]
    f = std["failures"]
    assert f["failed"] == 6 and f["language"] == 1 and f["manipulation"] == 3
    assert f["classes"]["unclassified"] == 1 and f["classes"]["error"] == 1
    assert f["classes"]["placed_off_target"] == 0
    assert (f["other_moved"], f["other_on_target"]) == (2, 1)
    assert std["tasks"]["0"]["failures"]["classes"]["moved_other"] == 1
    assert std["tasks"]["1"]["failures"]["manipulation"] == 2
    md = markdown(summarize(recs))
    assert "**1 language**" in md and "**3 manipulation**" in md
    assert "| **all** |  | 6 | 1 | 1 | 1 | 0 | 1 | 1 | 1 | 2 | 1 |" in md


def test_wilson_interval_matches_scipy():
    from scipy.stats import binomtest

    from sim_eval.report import wilson_interval

    for k, n in [(0, 10), (3, 10), (37, 50), (50, 50), (400, 500)]:
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert wilson_interval(k, n) == pytest.approx((ci.low, ci.high), abs=1e-6)
    summary = summarize([_rec(0, i, "none", i < 3) for i in range(10)])
    low, high = summary["conditions"]["none"]["suites"]["libero_spatial"]["tasks"]["0"]["wilson95"]
    assert (round(100 * low, 1), round(100 * high, 1)) == (10.8, 60.3)
