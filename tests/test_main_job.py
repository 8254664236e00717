"""The main job's chain at CI size: collect (scripted expert, new initial states) -> `pipeline ingest libero` ->
cache-vggt (embedded encoder) -> train with L_wm on -> export -> sim_eval, checking every stage's contract.

Rendering costs ~0.15 s per step here, so the collection keeps 2 demos of libero_spatial task 0 (~90 steps
each) at 32 px, and evaluation runs a few steps. Success rates belong to benchmarks/bench_learning.py.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

RES = 32  # collection / training resolution (px)
TASK = 0


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    from sim_eval.collect import main

    out = tmp_path_factory.mktemp("collect") / "demos"
    argv = [
        "--suite",
        "libero_spatial",
        "--tasks",
        str(TASK),
        "--episodes",
        "2",
        "--resolution",
        str(RES),
        "--workers",
        "1",
        "--action-noise",
        "0.3",
        "--out",
        str(out),
        "--no-progress",
    ]
    report = main(argv)
    return {"out": out, "argv": argv, "report": report}


@pytest.mark.slow  # the simulator collects demos first (the module's `collected` fixture: 140 s here)
def test_collection_keeps_successes_on_new_init_states_and_resumes(collected):
    from sim_eval.collect import ATTEMPTS_FILE, collect_seed, main
    from sim_eval.libero_env import load_init_states

    out, report = collected["out"], collected["report"]
    files = sorted(out.rglob("*_demo.hdf5"))
    assert report["kept"] == 2 == len(files)
    attempts = [json.loads(x) for x in (out / ATTEMPTS_FILE).read_text().splitlines()]
    assert len(attempts) == report["attempts"] >= 2
    assert sum(a["success"] for a in attempts) == 2
    official = load_init_states("libero_spatial", TASK)
    for a in attempts:
        assert a["seed"] == collect_seed(0, TASK, a["attempt"])
        # a new placement: no official init state within 1 mm for every movable object
        assert a["official_init_min_distance"] > 1e-3
    for path in files:
        with h5py.File(path, "r") as f:
            data = f["data"]
            assert data.attrs["obs_alignment"] == "before_action"
            assert json.loads(data.attrs["render"])["resolution"] == RES
            demo = data["demo_0"]
            init = np.asarray(demo.attrs["init_state"])
            assert init.shape == official.shape[1:]
            assert np.abs(official - init[None]).max(axis=1).min() > 1e-3  # not an official init state
            steps = demo["actions"].shape[0]
            assert demo["obs/agentview_rgb"].shape == (steps, RES, RES, 3)
            assert demo["obs/joint_states"].shape == (steps, 7)
            assert int(demo["dones"][-1]) == 1
    before = {p: _sha(p) for p in files}
    again = main(collected["argv"])  # rerun: every attempt is already in attempts.jsonl
    assert again["attempts"] == report["attempts"]
    assert len((out / ATTEMPTS_FILE).read_text().splitlines()) == len(attempts)
    assert {p: _sha(p) for p in files} == before


@pytest.mark.slow  # the simulator collects demos first (the module's `collected` fixture: 140 s here)
def test_collected_demos_ingest_with_the_actions_the_env_received(collected, tmp_path):
    from pipeline.cli import main
    from pipeline.dataset import ShardedDataset

    ds_dir = tmp_path / "ds"
    assert (
        main(
            [
                "ingest",
                "libero",
                str(collected["out"]),
                "--out",
                str(ds_dir),
                "--image-encoding",
                "raw",
                "--no-progress",
            ]
        )
        == 0
    )
    ds = ShardedDataset(str(ds_dir))
    assert ds.spec.notes["obs_alignment"] == "before_action"
    assert ds.spec.notes["render"]["quality"] == "fast"
    files = sorted(collected["out"].rglob("*_demo.hdf5"))
    by_key = {e["key"].split(":")[0].split("/")[-1]: e["episode_index"] for e in ds.episodes}
    for path in files:
        with h5py.File(path, "r") as f:
            demo = f["data/demo_0"]
            index = by_key[path.name]
            state, action = ds.arrays(index)
            np.testing.assert_array_equal(action, demo["actions"][()].astype(np.float32))
            np.testing.assert_array_equal(state[:, :3], demo["obs/ee_pos"][()].astype(np.float32))
            wrist = ds.frame(index, "eye_in_hand", 5)
            np.testing.assert_array_equal(wrist, demo["obs/eye_in_hand_rgb"][5][::-1])  # stored bottom-up
            # --action-noise perturbs the executed translation only; the expert's own command is kept beside it
            executed, expert = demo["actions"][()], demo["expert_actions"][()]
            assert np.abs(executed[:, :3] - expert[:, :3]).max() > 0.05
            np.testing.assert_array_equal(executed[:, 3:], expert[:, 3:])
            assert np.abs(executed).max() <= 1.0
    labels = tmp_path / "labels"
    assert (
        main(
            [
                "ingest",
                "libero",
                str(collected["out"]),
                "--out",
                str(labels),
                "--action-key",
                "expert_actions",
                "--image-encoding",
                "raw",
                "--no-progress",
            ]
        )
        == 0
    )
    ds2 = ShardedDataset(str(labels))
    assert ds2.spec.notes["action_key"] == "expert_actions"
    for path in files:
        with h5py.File(path, "r") as f:
            index = {e["key"].split(":")[0].split("/")[-1]: e["episode_index"] for e in ds2.episodes}[
                path.name
            ]
            np.testing.assert_array_equal(
                ds2.arrays(index)[1], f["data/demo_0/expert_actions"][()].astype(np.float32)
            )
    # the pairing that would shift a before_action file by one step is refused
    rc = main(
        [
            "ingest",
            "libero",
            str(files[0]),
            "--out",
            str(tmp_path / "next"),
            "--pairing",
            "next",
            "--no-progress",
        ]
    )
    assert rc == 2 and not (tmp_path / "next" / "dataset.json").exists()


def test_evaluation_observation_is_the_training_observation(tmp_path):
    """One rollout recorded by the collector; its training windows (ingest, raw images) must equal, tensor
    for tensor, what sim_eval hands the exported policy from the same simulator observations."""
    from model.vlm import preprocess_image
    from pipeline.cli import main
    from pipeline.dataset import ShardedDataset
    from sim_eval.demo_file import write_demo
    from sim_eval.episode import LiberoEpisode
    from sim_eval.libero_env import EnvConfig, setup_libero, task_info
    from sim_eval.obs_adapter import ObsAdapter
    from sim_eval.perturbations import Condition
    from sim_eval.policies import CheckpointPolicy, ScriptedPickPlace

    setup_libero()
    episode = LiberoEpisode(
        EnvConfig("libero_spatial", TASK, resolution=RES, render_quality="fast", robot_init_noise=0.02),
        collect=True,
    )
    try:
        obs = episode.reset(0, Condition(()), sampled_seed=123)
        expert, protocol_obs = ScriptedPickPlace(), []
        for _ in range(12):
            protocol_obs.append(obs)
            obs, _ = episode.step(expert.predict_action_chunk(obs)[0])
        trace, info = episode.trace, task_info("libero_spatial", TASK)
    finally:
        episode.close()
    record = {"attempt": 0, "seed": 123, "official_init_min_distance": 0.0}
    settings = {"resolution": RES, "render_quality": "fast", "policy": "scripted", "settle_steps": 10}
    write_demo(tmp_path / "src" / "t_demo.hdf5", info, trace, record, settings)
    ds_dir = tmp_path / "ds"
    assert (
        main(
            [
                "ingest",
                "libero",
                str(tmp_path / "src"),
                "--out",
                str(ds_dir),
                "--image-encoding",
                "raw",
                "--no-progress",
            ]
        )
        == 0
    )
    ds = ShardedDataset(str(ds_dir))
    seen = []

    class Recorder:  # stands in for the model: keeps what the policy adapter hands it
        def predict_action_chunk(self, observation):
            seen.append(observation)
            return np.zeros((1, 7), dtype=np.float32)

        def reset(self):
            pass

    policy = CheckpointPolicy(Recorder(), "test", ObsAdapter(ds.descriptor["spec"], "test"))
    state, _ = ds.arrays(0)
    for t, obs in enumerate(protocol_obs):
        policy.predict_action_chunk(obs)
        got = seen[-1]
        for view in ds.view_names:
            train_img = ds.frame(0, view, t)  # [H, W, 3] as the loader gives it
            np.testing.assert_array_equal(got[f"observation.images.{view}"], train_img)
            np.testing.assert_array_equal(
                preprocess_image(got[f"observation.images.{view}"], 64), preprocess_image(train_img, 64)
            )
        np.testing.assert_array_equal(got["observation.state"], state[t])
        assert got["task"] == ds.episodes[0]["task"]


@pytest.fixture(scope="module")
def cached(collected, tmp_path_factory):
    from pipeline.cli import main

    ds_dir = tmp_path_factory.mktemp("cached") / "ds"
    assert main(["ingest", "libero", str(collected["out"]), "--out", str(ds_dir), "--no-progress"]) == 0
    assert (
        main(
            [
                "cache-vggt",
                str(ds_dir),
                "--encoder",
                "embedded",
                "--resolution",
                "32",
                "--dtype",
                "bf16",
                "--no-progress",
            ]
        )
        == 0
    )
    cache = next((ds_dir / "caches").iterdir())
    return ds_dir, cache


@pytest.mark.slow  # the simulator collects demos first (the module's `collected` fixture: 140 s here)
def test_embedded_cache_says_what_it_is_and_the_trainer_takes_its_shapes(cached, tmp_path):
    from train.overrides import apply_overrides
    from train.recipes import debug
    from train.trainer import run

    ds_dir, cache = cached
    descriptor = json.loads((cache / "cache.json").read_text())
    assert descriptor["encoder"] == "vggt-omega-embedded" and cache.name.startswith("vggt-omega-embedded-")
    assert "NOT the pretrained VGGT-Omega" in descriptor["encoder_note"]
    assert descriptor["token_dim"] == 128 and descriptor["num_patch_tokens"] == 4  # (32 / 16)^2
    cfg = apply_overrides(
        debug(),
        [
            f"--data.roots={ds_dir}",
            f"--data.caches={cache}",
            f"--out_dir={tmp_path / 'run'}",
            "--steps=3",
            "--checkpoint.interval=3",
            "--data.batch_size=2",
            "--log.progress=false",
            "--log.tensorboard=false",
        ],
    )
    assert (cfg.model.world_model.num_patches, cfg.model.world_model.token_dim) == (16, 32)  # the recipe's
    result = run(cfg)
    assert any("num_patches: 16 -> 4 (from the cache)" in n for n in result["notes"])
    records = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    wm = [r["loss_wm"] for r in records if "loss_wm" in r]
    assert wm and all(np.isfinite(wm)) and min(wm) > 0
    meta = json.loads(next((tmp_path / "run" / "checkpoints").glob("step_*/meta.json")).read_text())
    assert meta["config"]["model"]["world_model"]["token_dim"] == 128  # the checkpoint records fitted sizes


@pytest.mark.slow  # the simulator collects demos first (the module's `collected` fixture: 140 s here)
def test_a_cache_that_does_not_fit_the_model_is_refused(cached, tmp_path):
    from train.data import DataError
    from train.overrides import apply_overrides
    from train.recipes import debug
    from train.trainer import run

    ds_dir, cache = cached
    cfg = apply_overrides(
        debug(),
        [
            f"--data.roots={ds_dir}",
            f"--data.caches={cache}",
            "--sizes_from_data=false",
            "--model.vggt_layer=3",
            f"--out_dir={tmp_path / 'run'}",
            "--steps=1",
            "--log.progress=false",
        ],
    )
    with pytest.raises(
        DataError,
        match=r"wm.patch_tokens of episode 0 has shape \(5, 4, 128\), model expects "
        r"\(5, 16, 32\)",
    ):
        run(cfg)


def test_collection_without_a_success_stops_and_keeps_no_demo(tmp_path):
    from sim_eval.collect import main

    out = tmp_path / "none"
    with pytest.raises(SystemExit, match=r"no successful episode for task\(s\) \[0\] of libero_spatial"):
        main(
            [
                "--suite",
                "libero_spatial",
                "--tasks",
                "0",
                "--episodes",
                "1",
                "--max-attempts",
                "1",
                "--max-steps",
                "3",
                "--resolution",
                str(RES),
                "--out",
                str(out),
                "--no-progress",
            ]
        )
    assert not list(out.rglob("*.hdf5"))
    with pytest.raises(SystemExit, match=r"suite libero_spatial has tasks 0..9; bad ids \[12\]"):
        main(["--suite", "libero_spatial", "--tasks", "12", "--out", str(tmp_path / "bad"), "--no-progress"])


def test_main_job_ingests_the_state_it_was_measured_with(tmp_path, monkeypatch):
    """The main job's ingest leaves the end-effector orientation out of the state (docs/design_notes.md), and a
    rerun over a dataset ingested with other state keys, or with fewer demos than the collection now holds,
    stops instead of training on it."""
    import main_job

    ran = []
    monkeypatch.setattr(main_job.Stages, "run", lambda self, name, cmd, env=None: ran.append((name, cmd)))
    out = tmp_path / "job"
    cache = out / "dataset" / "caches" / "vggt-omega-embedded-abc-L3-r64-eye_in_hand-pool1-s1-bf16"
    cache.mkdir(parents=True)
    (cache / "cache.json").write_text("{}")
    args = main_job.parse_args(["--out", str(out)])
    assert main_job.prepare_data(args, out, main_job.Stages(out)) == (out / "dataset", cache)
    ingest = next(cmd for name, cmd in ran if name == "ingest")
    keys = ingest[ingest.index("--state-keys") + 1]
    assert keys == "ee_pos,gripper_states,joint_states" and "ee_ori" not in keys
    assert ingest[ingest.index("--action-key") + 1] == "expert_actions"
    (out / "dataset" / "dataset.json").write_text(
        json.dumps({"options": {"state_keys": "ee_pos,ee_ori,gripper_states,joint_states"}})
    )
    (out / "collected").mkdir(parents=True, exist_ok=True)
    (out / "collected" / "report.json").write_text(json.dumps({"kept": 40, "attempts": 44}))
    with pytest.raises(SystemExit, match="holds state keys 'ee_pos,ee_ori,gripper_states,joint_states'"):
        main_job.prepare_data(args, out, main_job.Stages(out))
    # a rerun with more demos: the collection grew, the dataset did not
    (out / "dataset" / "dataset.json").write_text(
        json.dumps({"options": {"state_keys": keys}, "counts": {"episodes": 30}})
    )
    with pytest.raises(SystemExit, match="holds 30 episodes, the collection .* now has 40"):
        main_job.prepare_data(args, out, main_job.Stages(out))
    (out / "dataset" / "dataset.json").write_text(
        json.dumps({"options": {"state_keys": keys}, "counts": {"episodes": 40}})
    )
    assert main_job.prepare_data(args, out, main_job.Stages(out)) == (out / "dataset", cache)


@pytest.mark.slow  # the simulator collects demos first (the module's `collected` fixture: 140 s here)
def test_collected_demos_replay_with_ground_truth_depth(collected, cached, tmp_path):
    """`pipeline ingest robosuite --depth` re-renders the collection (its env_args, its bare BDDL file name, its
    MuJoCo states): the images equal the collected ones up to rendering noise, and the depth is the
    simulator's (what benchmarks/bench_geometry_probe.py builds on)."""
    from pipeline.cli import main
    from pipeline.dataset import ShardedDataset

    out = tmp_path / "replayed"
    cameras = "agentview:third_person:agentview,robot0_eye_in_hand:wrist:eye_in_hand"
    argv = ["ingest", "robosuite", str(collected["out"]), "--out", str(out), "--cameras", cameras]
    assert main([*argv, "--resolution", str(RES), "--limit-steps", "3", "--depth", "--no-progress"]) == 0
    replayed, recorded = ShardedDataset(str(out)), ShardedDataset(str(cached[0]))
    assert replayed.spec.view("eye_in_hand").depth and replayed.spec.view("agentview").depth
    by_file = {Path(e["key"].split(":")[0]).name: i for i, e in enumerate(recorded.episodes)}
    for i, e in enumerate(replayed.episodes):
        j = by_file[Path(e["key"].split(":")[0]).name]
        assert e["task"] == recorded.episodes[j]["task"]
        for view in ("agentview", "eye_in_hand"):
            for t in range(3):
                a = replayed.frame(i, view, t).astype(float)
                b = recorded.frame(j, view, t).astype(float)
                assert np.abs(a - b).mean() < 6, (view, t)  # same scene, same orientation (flipped: ~70)
                depth = replayed.depth(i, view, t)
                assert np.isfinite(depth).all() and depth.min() > 0.01 and depth.max() < 20
            # the cameras recomputed from the states equal those the collector recorded with each rendered frame
            # (docs/format.md "Cameras"): up to the motion of one physics substep
            again, kept = replayed.camera(i, view), recorded.camera(j, view)
            assert again is not None and kept is not None and kept.extrinsics is not None
            np.testing.assert_array_equal(again.intrinsics, kept.intrinsics[:3])
            np.testing.assert_allclose(again.extrinsics, kept.extrinsics[:3], atol=2e-3)
        wrist = recorded.camera(j, "eye_in_hand")
        assert wrist is not None and wrist.extrinsics is not None
        assert np.ptp(wrist.extrinsics[:, :3, 3], axis=0).max() > 0.05  # the wrist camera moves with the hand


def _fake_eval_results(cmd: list[str]) -> list[dict]:
    """What sim_eval/run.py would append for `cmd`: task 0 3/4, task 1 1/4 (one episode moved the other bowl,
    two grasped nothing, one dropped); `--instruction-shift` and `--perturb` as given."""
    told = int(cmd[cmd.index("--instruction-shift") + 1]) if "--instruction-shift" in cmd else 0
    cond = cmd[cmd.index("--perturb") + 1] if "--perturb" in cmd else "none"
    failures = [None, None, None, "dropped", None, "moved_other", "grasped_nothing", "grasped_nothing"]
    return [
        {
            "suite": "libero_spatial",
            "task_id": i // 4,
            "trial": i % 4,
            "condition": cond,
            "success": f is None,
            "instruction_task": (i // 4 + told) % 2,
            "outcome": {"failure": f, "other_moved": ["b"] if f == "moved_other" else []},
        }
        for i, f in enumerate(failures)
    ]


def _fake_stages(monkeypatch, main_job) -> list[tuple[str, list[str]]]:
    """Stand-ins for every stage: each writes what the real one leaves for the report (eval summaries, the
    trainer's metrics), and prepare_data runs a collect stage only. Returns the (name, command) log."""
    from sim_eval.report import write_reports

    ran: list[tuple[str, list[str]]] = []

    def fake_run(self, name, cmd, env=None):
        ran.append((name, cmd))
        self.times[name] = 1.0
        with open(self.log, "a") as f:
            f.write(json.dumps({"stage": name, "seconds": 1.0, "cpu_seconds": 1.5, "rc": 0}) + "\n")
        if name.startswith("eval"):
            out = Path(cmd[cmd.index("--out") + 1])
            out.mkdir(parents=True, exist_ok=True)
            (out / "results.jsonl").write_text(
                "\n".join(json.dumps(r) for r in _fake_eval_results(cmd)) + "\n"
            )
            write_reports(out)
        if name.startswith("train"):
            train_dir = Path(next(c for c in cmd if c.startswith("--out_dir=")).split("=", 1)[1])
            train_dir.mkdir(parents=True, exist_ok=True)
            line = {"step": 5, "loss_action": 0.5, "loss_wm": 0.2}
            (train_dir / "metrics.jsonl").write_text(json.dumps(line) + "\n")

    def fake_prepare(args, out, stages):
        stages.run("collect", ["--tasks", args.tasks])
        return out / "dataset", out / "dataset" / "caches" / "c"

    monkeypatch.setattr(main_job.Stages, "run", fake_run)
    monkeypatch.setattr(main_job, "prepare_data", fake_prepare)
    return ran


def _import_main_job():
    import main_job

    return main_job


def test_all_tasks_reach_every_stage_and_the_report_has_per_task_intervals(tmp_path, monkeypatch):
    """DEMO_TASKS=all goes through to the collector and every evaluation, a multi-task run adds the two language
    checks, and the report gives per-task Wilson intervals, the failure split and the stage times of all runs.
    The stages are stand-ins that write what each real stage writes (no simulator, no training)."""
    main_job = _import_main_job()
    ran = _fake_stages(monkeypatch, main_job)
    out_dir = tmp_path / "job"
    monkeypatch.setenv("DEMO_TASKS", "all")
    monkeypatch.setenv("DEMO_OUT", str(out_dir))
    report = main_job.main(["--skip-baselines"])
    names = [n for n, _ in ran]
    assert names[0] == "collect" and ran[0][1] == ["--tasks", "all"]
    evals = {n: cmd for n, cmd in ran if n.startswith("eval")}
    assert set(evals) == {"eval_policy", "eval_policy_paraphrased", "eval_policy_other_instruction"}
    assert all(cmd[cmd.index("--tasks") + 1] == "all" for cmd in evals.values())
    assert evals["eval_policy_paraphrased"][-2:] == ["--perturb", "language=2"]
    assert evals["eval_policy_other_instruction"][-2:] == ["--instruction-shift", "1"]
    assert evals["eval_policy_other_instruction"][evals["eval_policy"].index("--trials") + 1] == "10"
    policy = report["results"][0]
    assert policy["per_task"] == {"0": [3, 4], "1": [1, 4]} and policy["task_mean_rate"] == 0.5
    md = (out_dir / "report.md").read_text()
    # Wilson 95 % of 3/4: 30.1-95.4 %, of 1/4: 4.6-69.9 % (the score interval, z = 1.96)
    assert "| 0 | 3/4 | 75 % | 30-95 % |" in md and "| 1 | 1/4 | 25 % | 5-70 % |" in md
    assert "4 failed: 1 language (moved the other bowl), 3 manipulation (2 grasped nothing, 1 dropped)" in md
    checks = {c["check"]: c for c in report["language_checks"]}
    assert checks["eval_policy_other_instruction"]["failures"]["other_moved"] == 1
    assert "| eval_policy_paraphrased | `--perturb language=2` | 4/8 |" in md
    # a second invocation: the stage table sums both
    main_job.main(["--skip-baselines"])
    again = json.loads((out_dir / "report.json").read_text())
    assert again["stage_seconds_all_runs"]["eval_policy"] == 2.0
    assert again["stage_cpu_seconds_all_runs"]["eval_policy"] == 3.0
    # a single task has no other instruction: no language checks
    ran.clear()
    main_job.main(["--skip-baselines", "--tasks", "3", "--out", str(tmp_path / "one")])
    assert [n for n, _ in ran if n.startswith("eval")] == ["eval_policy"]
    with pytest.raises(SystemExit):
        main_job.parse_args(["--tasks", "0,x"])


def test_bench_learning_multitask_run_alone_with_language_checks(tmp_path, monkeypatch):
    """bench_learning --seeds '' --multitask all: the multi-task run only (no single-task configurations), its
    last point with the language checks, noop on every task, and the docs lines with Wilson intervals."""
    main_job = _import_main_job()
    ran = _fake_stages(monkeypatch, main_job)
    import benchmarks.bench_learning as bench

    argv = ["--seeds", "", "--multitask", "all", "--steps", "10", "--eval-at", "10", "--trials", "4"]
    result = bench.main([*argv, "--language-trials", "2", "--out", str(tmp_path / "b"), "--no-doc"])
    names = [n for n, _ in ran]
    assert [n for n in names if n.startswith("train")] == ["train tasksall_lambda0.1_seed0"]
    assert (
        "eval noop" in names and dict(ran)["eval noop"][dict(ran)["eval noop"].index("--tasks") + 1] == "all"
    )
    (run,) = result["runs"]
    point = run["points"][-1]
    assert point["per_task"] == {"0": [3, 4], "1": [1, 4]} and point["failures"]["language"] == 1
    assert [c["check"] for c in point["language"]] == ["paraphrased", "other_instruction"]
    assert result["stage_cpu_seconds"]["train tasksall_lambda0.1_seed0"] == 1.5
    lines = bench.analysis_lines(result)
    assert any("language check `--instruction-shift 1`" in x and "other bowl moved in 1" in x for x in lines)
    assert bench.wilson_text(3, 4) == "30-95 %"


def test_main_job_trains_the_encoder_then_caches_with_it(tmp_path, monkeypatch):
    """--encoder trained: the first --encoder-episodes collected demos re-rendered with depth and cameras (the
    main job's two views), pretraining under torchrun on them, then the cache from the exported checkpoint; the
    cache is found by that checkpoint's sha256 among others of the same resolution."""
    main_job = _import_main_job()

    ran = []
    monkeypatch.setattr(main_job.Stages, "run", lambda self, name, cmd, env=None: ran.append((name, cmd)))
    out = tmp_path / "job"
    for task in ("task_a", "task_b"):
        for seed in range(3):
            demo = out / "collected" / "libero_spatial" / task / f"seed{seed}_demo.hdf5"
            demo.parent.mkdir(parents=True, exist_ok=True)
            demo.write_bytes(b"demo")
    export = out / "encoder" / "encoder.safetensors"
    export.parent.mkdir(parents=True)
    export.write_bytes(b"trained weights")
    sha = hashlib.sha256(b"trained weights").hexdigest()
    caches = out / "dataset" / "caches"
    for name in (
        "vggt-omega-embedded-abc-L3-r64-eye_in_hand-pool1-s1-bf16",
        "vggt-omega-0123456789ab-L3-r64-x",
    ):
        (caches / name).mkdir(parents=True)
        (caches / name / "cache.json").write_text("{}")
    ours = caches / f"vggt-omega-{sha[:12]}-L3-r64-eye_in_hand-pool1-s1-bf16"
    ours.mkdir()
    (ours / "cache.json").write_text("{}")
    args = main_job.parse_args(["--out", str(out), "--encoder", "trained", "--encoder-episodes", "4"])
    assert main_job.prepare_data(args, out, main_job.Stages(out)) == (out / "dataset", ours)
    names = [name for name, _ in ran]
    assert (
        names.index("verify")
        < names.index("encoder_data")
        < names.index("encoder_train")
        < names.index("cache")
    )
    ingest = dict(ran)["encoder_data"]
    assert ingest[ingest.index("ingest") + 1] == "robosuite" and "--depth" in ingest
    assert ingest[ingest.index("--cameras") + 1] == main_job.ENCODER_CAMERAS
    linked = sorted(p.resolve() for p in (out / "encoder_demos").iterdir())
    assert linked == sorted(out.rglob("collected/**/*.hdf5"))[:4]  # the first four, by path
    train = dict(ran)["encoder_train"]
    assert "train/pretrain_encoder.py" in train and "--config" in train and "encoder_main_job" in train
    assert f"--data.roots={out / 'encoder_dataset'}" in train and "--data.resolution=64" in train
    cache = dict(ran)["cache"]
    assert cache[cache.index("--checkpoint") + 1] == str(export)
    # a rerun over an encoder dataset of another size stops instead of training on it
    (out / "encoder_dataset").mkdir()
    (out / "encoder_dataset" / "dataset.json").write_text(json.dumps({"counts": {"episodes": 3}}))
    with pytest.raises(SystemExit, match="holds 3 episodes, --encoder-episodes asks for 4"):
        main_job.prepare_data(args, out, main_job.Stages(out))
    with pytest.raises(SystemExit):
        main_job.parse_args(["--encoder", "trained", "--vggt-checkpoint", str(export)])
