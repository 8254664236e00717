"""A policy trained on LeRobot SO-101 data drives a (fake) SO-101 through lerobot-rollout: recorded with lerobot's
writer -> `pipeline ingest lerobot` -> train/pretrain (debug recipe) -> `train.export --format lerobot` ->
`python -m lerobot_policy_gwm_vla.rollout` with the fake robot of tests/plugins (it records every observation
and every action it receives). The actions must be the model's own chunk on those observations, in the
robot's joint units and order, at the rollout's rate; a robot with other joint names is refused before it moves.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _lerobot_fixtures import NAMES, TASKS, H, W, write_so101
from _training import train_tiny

PLUGINS = Path(__file__).parent / "plugins"
sys.path.insert(0, str(PLUGINS))  # the fake robot, for its frame() (subprocesses get it on PYTHONPATH)
N_ACTION_STEPS, SEED, FPS = 4, 3, 10


@pytest.fixture(scope="module")
def so101_policy(tmp_path_factory):
    from pipeline.cli import main as pipeline_main
    from train.export import main as export_main

    root = tmp_path_factory.mktemp("so101_rollout")
    write_so101(root / "lerobot")
    ds = root / "ds"
    assert pipeline_main(["ingest", "lerobot", str(root / "lerobot"), "--out", str(ds), "--no-progress"]) == 0
    train_tiny(ds, root / "run")
    policy = root / "policy"
    assert (
        export_main(
            [
                str(root / "run" / "checkpoints"),
                "--out",
                str(policy),
                "--format",
                "lerobot",
                "--n-action-steps",
                str(N_ACTION_STEPS),
                "--seed",
                str(SEED),
            ]
        )
        == 0
    )
    return {"root": root, "policy": policy}


def rollout(
    policy: Path, tmp: Path, *robot_args: str, actions: int = 6
) -> tuple[subprocess.CompletedProcess, list]:
    record = tmp / "robot.jsonl"
    env = dict(
        os.environ,
        HF_HUB_OFFLINE="1",
        HF_LEROBOT_HOME=str(tmp / "hf_home"),
        PYTHONPATH=os.pathsep.join([str(PLUGINS), os.environ.get("PYTHONPATH", "")]),
    )
    cmd = [
        sys.executable,
        "-m",
        "lerobot_policy_gwm_vla.rollout",
        "--robot.discover_packages_path=lerobot_robot_fake_so101",
        "--robot.type=fake_so101",
        f"--robot.record_path={record}",
        f"--robot.calibration_dir={tmp / 'calibration'}",
        f"--robot.max_actions={actions}",
        f"--robot.image_height={H}",
        f"--robot.image_width={W}",
        *robot_args,
        f"--policy.path={policy}",
        f"--fps={FPS}",
        "--duration=120",
        f"--task={TASKS[0]}",
        "--device=cpu",
        "--return_to_initial_position=false",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=400, env=env, cwd=tmp)
    lines = [json.loads(line) for line in record.read_text().splitlines()] if record.exists() else []
    return out, lines


def _model_chunk(model, obs_entry: dict, cameras=("front", "wrist")) -> np.ndarray:
    """model.gwm_vla's chunk on the observation the fake robot recorded (its images are a function of the index)."""
    from lerobot_robot_fake_so101.fake_so101 import frame

    observation = {f"observation.images.{c}": frame(obs_entry["obs"], i, H, W) for i, c in enumerate(cameras)}
    observation["observation.state"] = np.asarray([obs_entry["state"][n] for n in NAMES], np.float32)
    observation["task"] = TASKS[0]
    return model.predict_action_chunk(observation)  # [T, 6], robot units


@pytest.mark.slow  # launches a long-running tool (torchrun or a LeRobot CLI)
def test_fake_so101_receives_the_models_actions_in_joint_units_and_order(so101_policy, tmp_path):
    from model.gwm_vla import load_policy

    run, lines = rollout(so101_policy["policy"], tmp_path, actions=6)
    assert run.returncode == 0, run.stderr[-4000:]
    observations = [e for e in lines if "obs" in e]
    actions = [e for e in lines if "action" in e]
    assert len(actions) == 6
    for a in actions:
        assert a["keys"] == NAMES  # the robot's joint order, by name
    # one observation per tick (rollout reads one more at start-up, before the loop)
    ticks = [a["after_obs"] for a in actions]
    assert ticks == list(range(ticks[0], ticks[0] + 6))
    by_index = {e["obs"]: e for e in observations}
    # the queue: actions 1..4 come from the chunk on the first tick's observation, 5..6 from the 5th tick's
    model = load_policy(so101_policy["policy"])
    model.reset(SEED)
    first = _model_chunk(model, by_index[ticks[0]])
    second = _model_chunk(model, by_index[ticks[N_ACTION_STEPS]])
    expected = np.concatenate([first[:N_ACTION_STEPS], second[: 6 - N_ACTION_STEPS]])
    got = np.asarray([[a["values"][n] for n in NAMES] for a in actions], np.float32)
    # robot units (the postprocessor unnormalised them); equal up to float reduction order: the rollout process
    # and this one may run torch with other thread counts (in one process the plugin test checks bitwise)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    # the rollout's rate: never faster than --fps (the first tick pays warm-up)
    gaps = np.diff([a["t"] for a in actions])
    assert np.median(gaps) >= 0.9 / FPS, gaps


@pytest.mark.slow  # launches a long-running tool (torchrun or a LeRobot CLI)
def test_a_robot_with_other_joint_names_is_refused_before_it_moves(so101_policy, tmp_path):
    swapped = "[shoulder_lift,shoulder_pan,elbow_flex,wrist_flex,wrist_roll,gripper]"
    run, lines = rollout(so101_policy["policy"], tmp_path, f"--robot.motors={swapped}", actions=2)
    assert run.returncode != 0
    assert "robot state ['shoulder_lift.pos', 'shoulder_pan.pos'" in run.stderr, run.stderr[-3000:]
    assert "robot action keys" in run.stderr
    assert not [e for e in lines if "action" in e]
