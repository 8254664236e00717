"""A fake SO-101 follower for lerobot-rollout tests (no hardware): LeRobot's robot-plugin layout
(`FakeSO101Config` in config_fake_so101.py, `FakeSO101` in fake_so101.py), found with
`--robot.discover_packages_path=lerobot_robot_fake_so101` and tests/plugins on PYTHONPATH.

It returns SO-101-shaped observations ("<motor>.pos" floats, uint8 H x W x 3 cameras drawn by `frame`) and
writes every observation and every action it receives to `record_path` (JSON lines), so a test can replay the
policy on the exact observations and compare the actions.
"""

from .config_fake_so101 import FakeSO101Config
from .fake_so101 import FakeSO101, frame

__all__ = ["FakeSO101", "FakeSO101Config", "frame"]
