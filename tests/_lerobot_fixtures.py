"""An SO-101-shaped LeRobot v3 dataset written with lerobot's own writer (shared by the ingest and plugin tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from _droid_fixtures import pattern_frame

H, W, FPS, HORIZON = 64, 96, 30, 8
MOTORS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
NAMES = [f"{m}.pos" for m in MOTORS]
LENGTHS = (12, 9, 7)
TASKS = ("pick up the red cube", "put the cube in the box", "pick up the red cube")


def so101_features() -> dict:
    f = {
        f"observation.images.{cam}": {
            "dtype": "video",
            "shape": (H, W, 3),
            "names": ["height", "width", "channels"],
        }
        for cam in ("front", "wrist")
    }
    f["observation.state"] = {"dtype": "float32", "shape": (6,), "names": NAMES}
    f["action"] = {"dtype": "float32", "shape": (6,), "names": NAMES}
    return f


def write_so101(root: Path) -> list[dict]:
    """Three SO-101 episodes (degrees / 0-100 like the real arm) -> lerobot's writer; returns the truth."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(0)
    ds = LeRobotDataset.create(
        repo_id="test/so101", fps=FPS, features=so101_features(), root=root, robot_type="so101_follower"
    )
    truth = []
    for e, T in enumerate(LENGTHS):
        state = np.concatenate([rng.uniform(-90, 90, (T, 5)), rng.uniform(0, 100, (T, 1))], 1).astype(
            np.float32
        )
        action = (state + rng.normal(0, 2, state.shape)).astype(np.float32)
        for t in range(T):
            ds.add_frame(
                {
                    "observation.images.front": pattern_frame(e * 40 + t, H, W),
                    "observation.images.wrist": pattern_frame(e * 40 + t + 17, H, W),
                    "observation.state": state[t],
                    "action": action[t],
                    "task": TASKS[e],
                }
            )
        ds.save_episode()
        truth.append({"state": state, "action": action})
    ds.finalize()
    return truth
