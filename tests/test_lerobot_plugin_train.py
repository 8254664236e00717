"""LeRobot's own trainer trains the plugin's GWM-VLA (`lerobot-train`, CPU, offline): a fresh policy from a recipe
(`--policy.type=gwm_vla --policy.model_config=tiny`) on a LeRobot dataset written by LeRobot's writer, then a
fine-tune of the folder it saved (`--policy.path`, where lerobot-train overrides the normalizer steps). The
folder's processors normalise by the training code's rule with the dataset's statistics; fine-tuning moves the
VLM and the action head and leaves the frozen world model bitwise (action loss only: no cache)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

SIZE, LENGTHS, NAMES = 32, (7, 6), ["x", "y", "z", "roll", "gripper"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """Two episodes, two PNG cameras (32 px), a 5-D state and action with names, one constant state dim."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("lerobot_train") / "data"
    image = {"dtype": "image", "shape": (SIZE, SIZE, 3), "names": ["height", "width", "channels"]}
    vector = {"dtype": "float32", "shape": (len(NAMES),), "names": NAMES}
    features = {
        "observation.images.front": image,
        "observation.images.wrist": image,
        "observation.state": vector,
        "action": vector,
    }
    ds = LeRobotDataset.create(repo_id="test/gwm", fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for length in LENGTHS:
        state = (rng.normal(size=(length, len(NAMES))) * [1, 2, 3, 4, 0]).astype(
            np.float32
        )  # gripper constant
        for t in range(length):
            ds.add_frame(
                {
                    "observation.images.front": rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8),
                    "observation.images.wrist": rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8),
                    "observation.state": state[t],
                    "action": (state[t] + rng.normal(0, 0.1, len(NAMES))).astype(np.float32),
                    "task": "stack the cubes",
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


def lerobot_train(dataset: Path, out: Path, steps: int, *policy: str) -> str:
    cmd = [
        str(Path(sys.executable).with_name("lerobot-train")),
        "--dataset.repo_id=test/gwm", f"--dataset.root={dataset}", *policy,
        "--policy.device=cpu", "--policy.push_to_hub=false",
        f"--steps={steps}", "--batch_size=2", "--num_workers=0", "--log_freq=1", f"--save_freq={steps}",
        "--wandb.enable=false", f"--output_dir={out}",
    ]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    log = proc.stdout + proc.stderr
    losses = [float(x) for x in re.findall(r"\bloss_action:([-+.\deE]+)", log)]
    assert len(losses) == steps and np.isfinite(losses).all(), losses
    return log


def saved(out: Path, steps: int) -> Path:
    return out / "checkpoints" / f"{steps:06d}" / "pretrained_model"


def normalizer_stats(folder: Path) -> dict[str, torch.Tensor]:
    """The preprocessor's normalizer_processor state (LeRobot's step: "<key>.mean" / "<key>.std" tensors)."""
    (state,) = folder.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")
    return load_file(state)


def test_lerobot_train_trains_a_fresh_policy_then_fine_tunes_it(dataset, tmp_path):
    from lerobot_policy_gwm_vla.modeling_gwm_vla import GwmVlaPolicy

    fresh = tmp_path / "fresh"
    log = lerobot_train(
        dataset, fresh, 2, "--policy.type=gwm_vla", "--policy.model_config=tiny", "--policy.n_action_steps=4"
    )
    assert f"dataset.num_frames={sum(LENGTHS)}" in log and "Effective batch size: 2 x 1" in log
    first = saved(fresh, 2)
    cfg = json.loads((first / "config.json").read_text())
    assert cfg["type"] == "gwm_vla" and cfg["model_config"] == "tiny"
    assert (cfg["model"]["state_dim"], cfg["model"]["action_dim"]) == (5, 5)
    assert [v["name"] for v in cfg["dataset"]["views"]] == ["front", "wrist"]
    assert cfg["dataset"]["state_names"] == NAMES == cfg["state_input_names"]

    # the fresh processors: model.processor.Normalizer's rule, mean / max(std, 1e-6), on the dataset's stats
    meta = json.loads((dataset / "meta" / "stats.json").read_text())
    stats = normalizer_stats(first)
    for key in ("observation.state", "action"):
        np.testing.assert_array_equal(stats[f"{key}.mean"].numpy(), np.float32(meta[key]["mean"]))
        std = np.maximum(np.float32(meta[key]["std"]), np.float32(1e-6))
        np.testing.assert_array_equal(stats[f"{key}.std"].numpy(), std)
    assert stats["observation.state.std"][4] == np.float32(1e-6)  # the constant dim: the training floor

    policy = GwmVlaPolicy.from_pretrained(str(first))  # the saved folder loads strictly
    assert not any(p.requires_grad for p in policy.model.world_model.parameters())

    tuned = tmp_path / "tuned"
    lerobot_train(dataset, tuned, 1, f"--policy.path={first}")
    before, after = load_file(first / "model.safetensors"), load_file(saved(tuned, 1) / "model.safetensors")
    assert before.keys() == after.keys()
    moved = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert moved == {"vlm", "action_head"}, moved  # the world model is frozen, the normaliser buffers stay
    # lerobot-train --policy.path re-normalises with the dataset's stats by LeRobot's rule: the raw std
    tuned_std = normalizer_stats(saved(tuned, 1))["observation.state.std"]
    np.testing.assert_array_equal(tuned_std.numpy(), np.float32(meta["observation.state"]["std"]))
