from dataclasses import dataclass, field

from lerobot.robots.config import RobotConfig

SO101_MOTORS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]


@RobotConfig.register_subclass("fake_so101")
@dataclass
class FakeSO101Config(RobotConfig):
    record_path: str | None = (
        None  # JSON lines: {"obs": ...} per get_observation, {"action": ...} per send_action
    )
    motors: list[str] = field(default_factory=lambda: list(SO101_MOTORS))
    # not "cameras": RobotConfig.__post_init__ expects CameraConfig objects there
    camera_names: list[str] = field(default_factory=lambda: ["front", "wrist"])
    image_height: int = 64
    image_width: int = 96
    initial_positions: list[float] = field(default_factory=lambda: [0.0, -10.0, 10.0, 30.0, -5.0, 40.0])
    # raise KeyboardInterrupt after the N-th action: lerobot's rollout catches it and tears down normally
    max_actions: int | None = None
