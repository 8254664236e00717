"""The result-file logic of benchmarks/bench_robustness.py (benchmarks/robustness_results.py, _report.py): Wilson
intervals against scipy and the closed form, robustness ratios, the evaluation plan and its sim_eval --trials
values, the refusal to mix results, chunk-level resume, and the rendered section's pending cells. No simulator:
the stages themselves run in the benchmark (its tiny configuration is in docs/benchmarks.md)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from scipy.stats import binomtest

from benchmarks import robustness_results as rr  # noqa: E402
from benchmarks.robustness_report import render  # noqa: E402
from common.exitcodes import BadInput  # noqa: E402
from sim_eval.run import parse_trials  # noqa: E402


@pytest.mark.parametrize("k,n", [(0, 10), (10, 10), (1, 3), (37, 50), (64, 100), (75, 100), (7, 250)])
def test_wilson_matches_scipy(k, n):
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert rr.wilson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-12)


def test_wilson_closed_forms():
    z2 = 1.959963984540054**2
    assert rr.wilson(0, 10) == pytest.approx((0.0, z2 / (10 + z2)))  # k = 0: upper bound z^2 / (n + z^2)
    assert rr.wilson(10, 10) == pytest.approx((10 / (10 + z2), 1.0))
    assert rr.wilson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="11 successes out of 10"):
        rr.wilson(11, 10)


@pytest.mark.parametrize("trials", [[5], [0, 5, 10], [3, 4, 5, 9], list(range(50))])
def test_trials_argument_selects_exactly_the_chunk(trials):
    """sim_eval's own parser reads the value back as the chunk's trials ('5' alone would mean 0..4)."""
    assert parse_trials(rr.trials_argument(trials)) == sorted(trials)


def test_plan_chunks_pairs_perturbed_with_clean_states_and_covers_the_rest():
    paired, rest = rr.plan_chunks(list(range(50)), list(range(0, 50, 5)), ["camera", "light"], 2.0, 10)
    assert [c.condition for c in paired] == ["none", "camera=2", "light=2"]
    assert all(c.trials == tuple(range(0, 50, 5)) for c in paired)
    covered = [t for c in rest for t in c.trials]
    assert sorted(covered) == sorted(set(range(50)) - set(range(0, 50, 5)))
    assert len(covered) == len(set(covered)) and all(len(c.trials) <= 10 for c in rest)
    assert rest[0].key == "none@1-4,6-9,11-12"
    with pytest.raises(ValueError, match=r"perturbed init states \[60\]"):
        rr.plan_chunks(list(range(50)), [0, 60], ["camera"], 2.0, 10)
    with pytest.raises(ValueError, match="unknown perturbation 'lighting'"):
        rr.plan_chunks([0], [0], ["lighting"], 2.0, 10)


def _policy(clean: dict[int, bool], **perturbed: dict[int, bool]) -> dict:
    chunks = {"c": {"condition": "none", "outcomes": {str(t): s for t, s in clean.items()}}}
    for name, res in perturbed.items():
        chunks[name] = {"condition": f"{name}=2", "outcomes": {str(t): s for t, s in res.items()}}
    return {"chunks": chunks}


def test_robustness_is_perturbed_over_clean_on_the_same_states():
    clean = {0: True, 5: True, 10: False, 15: True, 20: True}
    camera = {0: True, 5: False, 10: True, 15: False}  # state 20 not perturbed: left out of both counts
    assert rr.robustness(camera, clean) == pytest.approx(2 / 3)
    assert rr.robustness({0: True}, {0: False}) is None  # clean never succeeds there: undefined
    seeds = [_policy(clean, camera=camera), _policy({0: True, 5: True}, camera={0: True, 5: True})]
    assert rr.pooled_robustness(seeds, "camera=2") == pytest.approx((2 + 2) / (3 + 2))
    assert rr.pooled(seeds, "none") == (6, 7)
    assert rr.pooled(seeds, "none", [0, 5]) == (4, 4)


def test_compare_reads_the_intervals():
    assert rr.compare(45, 50, 10, 50).startswith("holds")
    assert rr.compare(10, 50, 45, 50).startswith("fails")
    assert "overlap" in rr.compare(38, 50, 34, 50)
    assert rr.compare(1, 2, 0, 0) == "pending"


def test_fingerprint_checkpoint_and_policy_mismatches_are_refused(tmp_path):
    path = tmp_path / "r.json"
    result = rr.new_result("id")
    rr.merge_fingerprint(result, path, {"steps": 1500, "clean_trials": (0, 1)})
    rr.merge_fingerprint(result, path, {"steps": 1500, "clean_trials": [0, 1], "demos": "abc"})  # same / new
    with pytest.raises(
        BadInput, match=r"r\.json: fingerprint key 'steps' is 1500 there, 750 in this run; key 'c"
    ):
        rr.merge_fingerprint(result, path, {"steps": 750, "clean_trials": [0], "chunk": 5})
    assert result["fingerprint"] == {"steps": 1500, "clean_trials": [0, 1], "demos": "abc"}  # nothing merged
    with pytest.raises(BadInput, match="fingerprint key 'demos'"):
        rr.merge_fingerprint(result, path, {"demos": "other"})
    rr.set_encoder_checkpoint(result, path, None)  # no checkpoint this time: the stored one stays
    rr.set_encoder_checkpoint(result, path, "aa")
    rr.set_encoder_checkpoint(result, path, None)
    assert result["encoder_checkpoint_sha256"] == "aa"
    with pytest.raises(BadInput, match="'encoder_checkpoint_sha256' is aa there"):
        rr.set_encoder_checkpoint(result, path, "bb")
    spec = rr.PolicySpec("random-init", 0.1, 0)
    rr.check_policy_sha(result, path, spec, "p1")
    with pytest.raises(BadInput, match="policies.random-init_lambda0.1_seed0.policy_sha256 is p1"):
        rr.check_policy_sha(result, path, spec, "p2")


def test_load_result_names_the_file_and_key(tmp_path):
    assert rr.load_result(tmp_path / "absent.json") is None
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"schema": "bench_learning/1"}))
    with pytest.raises(BadInput, match=r"bad\.json: key 'schema' is 'bench_learning/1'"):
        rr.load_result(bad)
    bad.write_text("{not json")
    with pytest.raises(BadInput, match=r"bad\.json: not a readable result file"):
        rr.load_result(bad)
    good = rr.new_result("id")
    rr.save_result(good, tmp_path / "good.json")
    assert rr.load_result(tmp_path / "good.json") == good


def test_chunk_record_takes_the_chunks_episodes_and_needs_all_of_them():
    chunk = rr.Chunk("camera=2", (0, 5))
    episodes = [
        {"trial": 0, "condition": "camera=2", "success": True, "steps": 90, "episode_seconds": 30.0},
        {"trial": 5, "condition": "camera=2", "success": False, "steps": 220, "episode_seconds": 70.0},
        {"trial": 5, "condition": "none", "success": True, "steps": 80, "episode_seconds": 25.0},
        {"trial": 10, "condition": "camera=2", "success": True, "steps": 80, "episode_seconds": 25.0},
    ]
    record = rr.chunk_record(chunk, episodes, 61.0, 2)
    assert record["outcomes"] == {"0": True, "5": False}
    assert (record["policy_steps"], record["episode_seconds"], record["errors"]) == (310, 100.0, 0)
    with pytest.raises(ValueError, match=r"chunk camera=2@0,5: sim_eval has no episode for trials \[5\]"):
        rr.chunk_record(chunk, episodes[:1], 61.0, 2)


def _result_with_random_init_only() -> dict:
    result = rr.new_result("id")
    result["plan"] = {
        "command": "uv run python benchmarks/bench_robustness.py",
        "lambdas": [0.1, 0.0],
        "seeds": {"random-init": [0], "geometry-trained": [0, 1, 2]},
        "dimensions": ["camera"],
        "severity": 2.0,
        "clean_trials": [0, 1, 2, 3],
        "perturb_trials": [0, 1],
    }
    result["fingerprint"] = {"episodes": 40, "steps": 1500, "task": 0, "suite": "libero_spatial"}
    result["policies"]["random-init_lambda0.1_seed0"] = {
        "encoder": "random-init",
        "lambda": 0.1,
        "seed": 0,
        "chunks": {
            "none@0-1": {"condition": "none", "outcomes": {"0": True, "1": True}, "episode_seconds": 50.0,
                         "policy_steps": 200, "seconds": 40.0, "workers": 2},
            "camera=2@0-1": {"condition": "camera=2", "outcomes": {"0": True, "1": False},
                             "episode_seconds": 80.0, "policy_steps": 300, "seconds": 50.0, "workers": 2},
        },
    }  # fmt: skip
    return result


def test_render_marks_every_cell_without_results_pending():
    text = render(_result_with_random_init_only())
    rows = [line for line in text.splitlines() if line.startswith("| geometry-trained |")]
    assert len(rows) == 6 + 2  # 3 seeds x 2 lambdas per policy, 2 cells pooled
    assert all("pending" in row for row in rows)
    assert "**pending: no --encoder-checkpoint given yet**" in text
    lo, hi = rr.wilson(2, 2)
    assert f"2/2 = 100 % [{100 * lo:.0f}-{100 * hi:.0f}]" in text
    assert "1/2 (ρ 0.50)" in text  # camera: 1 of the 2 states that succeed clean
    assert "- (c) clean: geometry-trained pending vs random-init 2/2" in text
    assert "- (a) random-init: pending" in text


def test_bad_trial_options_name_the_option(capsys):
    from benchmarks import bench_robustness as br

    with pytest.raises(SystemExit) as exit_info:
        br.parse_args(["--perturb-trials", "0"])  # sim_eval's 'N' form: the first 0 states
    assert exit_info.value.code == 2
    assert "--perturb-trials: --trials '0': needs at least one trial" in capsys.readouterr().err


def test_bench_skips_recorded_chunks_and_records_new_ones(tmp_path, monkeypatch):
    """Chunk-level resume: a chunk in the result file runs no stage; a new one runs sim_eval once with exactly
    its trials and condition and is recorded from sim_eval's results.jsonl."""
    from benchmarks import bench_robustness as br

    args = br.parse_args(
        ["--out", str(tmp_path), "--no-doc", "--clean-trials", "4", "--perturb-trials", "0,1"]
    )
    bench = br.Bench(args)
    spec = rr.PolicySpec("random-init", 0.1, 0)
    record = rr.policy_record(bench.result, spec)
    record["train"] = {"seconds": 1.0}
    policy = bench.policy_dir(spec) / "policy"
    policy.mkdir(parents=True)
    (policy / "config.json").write_text("{}")
    ran = []

    def fake_sim_eval(self, name, cmd, env=None):  # what sim_eval/run.py leaves in --out
        ran.append(cmd)
        out = Path(cmd[cmd.index("--out") + 1])
        out.mkdir(parents=True, exist_ok=True)
        (out / "settings.json").write_text(json.dumps({"checkpoint_sha256": "p1"}))
        condition = cmd[cmd.index("--perturb") + 1] if "--perturb" in cmd else "none"
        with open(out / "results.jsonl", "a") as f:
            for t in parse_trials(cmd[cmd.index("--trials") + 1]):
                line = {"suite": "libero_spatial", "task_id": 0, "trial": t, "condition": condition}
                f.write(
                    json.dumps({**line, "success": t % 2 == 0, "steps": 10, "episode_seconds": 1.0}) + "\n"
                )

    monkeypatch.setattr(br.main_job.Stages, "run", fake_sim_eval)
    camera = next(c for c in args.paired if c.condition == "camera=2")
    record["chunks"][camera.key] = {"condition": "camera=2", "outcomes": {"0": True, "1": True}}
    bench.run_chunk(spec, camera, tmp_path, tmp_path)
    assert ran == []
    clean = next(c for c in args.paired if c.condition == "none")
    bench.run_chunk(spec, clean, tmp_path, tmp_path)
    assert len(ran) == 1 and ran[0][ran[0].index("--trials") + 1] == "0,1" and "--perturb" not in ran[0]
    assert record["chunks"][clean.key]["outcomes"] == {"0": True, "1": False}
    assert rr.load_result(tmp_path / "result.json")["policies"][spec.name]["policy_sha256"] == "p1"
